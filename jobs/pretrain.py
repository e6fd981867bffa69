"""Work unit: one PretrainJob worker process (what each PyTorchJob replica runs under torchrun).

    torchrun --nnodes N --nproc-per-node G jobs/pretrain.py --resource pretrain.json
"""

import sys

from ldm_core.train.job import main

if __name__ == "__main__":
    sys.exit(main())
