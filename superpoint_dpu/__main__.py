"""`python -m superpoint_dpu ARGS` is `superpoint-dpu ARGS`; torchrun starts QAT on each rank this way:
`torchrun --nproc-per-node 2 -m superpoint_dpu qat --images DIR --out runs/int8 --batch 4`."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
