"""MODIP end to end on one task: ``python -m torchrl_modip.train`` run from a checkout.

    python examples/modip_d4rl.py                                  # hopper, quick preset
    python examples/modip_d4rl.py task=halfcheetah preset=paper device=cuda seed=3
    python examples/modip_d4rl.py -m seed=0,1,2 ablation=none,prior_mlp   # a Hydra sweep
    python examples/modip_d4rl.py resume=true                      # continue the latest run

The trainer, its Hydra configuration and the dataset fallback live in the installed package
(:mod:`torchrl_modip.train`, also the console script ``torchrl-modip-train``); this script only
forwards its arguments, so the example and the installed command are the same program.
"""

from __future__ import annotations

import sys

from torchrl_modip.train import main

if __name__ == "__main__":
    sys.exit(main())
