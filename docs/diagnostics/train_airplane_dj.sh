#!/bin/bash
# The airplane on the disjoint data (data/airplane_dj), fine-tuned from the shipped bundle
# (session 37): its full recipe (the JSON "extra" records it) took 2.7 h, more than a session
# leaves beside the evaluation. The PCN encoder is kept (frozen), so every latent the PSNs,
# prior and classifier learn stays in the shipped space; what reads the cut shapes is trained
# again on them: the voxel decoder, both placement heads, the refiner, the sampler, the implicit
# decoder, all four PSNs (their codes change, so they train from scratch), bank and prior.
set -e
cd "$(dirname "$0")/../.."
source .venv/bin/activate  # python3 build.py setup makes it
R=runs/airplane_dj_ft; D=data/airplane_dj; T="python -m weights_tools train --category airplane --data $D --out $R --threads 2"
[ -d $R/weights ] || python -m weights_tools export --unpack --run $R --out diverse_parts/weights/airplane
$T --stage reconstruction
$T --stage placement --warm-start 0.3
$T --stage refiner --warm-start 0.3 --epochs-scale 0.5
$T --stage sampler
$T --stage decoder --warm-start 0.3 --epochs-scale 0.4
$T --stage psn --psn mdn,cgan,cimle,cddpm --psn-config cimle.sharpen=1 --psn-config cddpm.sharpen=1 --psn-config mdn.sharpen=1 --psn-config cgan.sharpen=1
$T --stage bank
$T --stage prior
echo DONE
