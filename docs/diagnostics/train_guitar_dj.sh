#!/bin/bash
# The shipped guitar bundle's recipe (sessions 2-28, its json "extra" records), on the disjoint data.
set -e
cd "$(dirname "$0")/../.."
R=runs/guitar_dj; D=data/guitar_dj; T="python -m weights_tools train --category guitar --data $D --out $R --threads 2"
source .venv/bin/activate  # python3 build.py setup makes it
$T --stage pcn
$T --stage reconstruction
$T --stage reconstruction --epochs-scale 3
$T --stage decoder --epochs-scale 2.0
$T --stage decoder --warm-start 0.3
$T --stage sampler
$T --stage psn --psn mdn,cgan,cimle,cddpm --psn-config cimle.sharpen=1 --psn-config cddpm.sharpen=1 --psn-config mdn.sharpen=1 --psn-config cgan.sharpen=1
$T --stage bank
$T --stage prior --prior-components 16
rm -rf /tmp/b_dj; mkdir -p /tmp/b_dj
python -m weights_tools export --run $R --out /tmp/b_dj/guitar --category guitar
echo DONE
