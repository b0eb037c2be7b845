"""One-off (session 37): each MDN component's weight and std on the test pairs' codes.

    PYTHONPATH=. python docs/diagnostics/mdn_spread.py RUN/cache/psn_codes.safetensors BUNDLE...

RUN is a run folder whose psn stage cached its codes (train --stage psn or sharpen).
"""
import sys

import torch
from safetensors.torch import load_file

from diverse_parts.engine import weights as W

y = load_file(sys.argv[1])["y_test"]
for b in sys.argv[2:]:
    m = W.load_module(b, "psn_mdn")
    with torch.no_grad():
        lw, mu, ls = m.mixture(y)
    print(b, "weights", [round(float(v), 3) for v in lw.exp().mean(0)],
          "mean std per dimension", [round(float(v), 3) for v in ls.exp().mean((0, 2))])
