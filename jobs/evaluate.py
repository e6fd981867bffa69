"""Work unit: evaluate a trained PretrainJob by the paper's protocol and write its report.

    python jobs/evaluate.py --resource pretrain.json [--device cuda]
"""

import sys

from ldm_core.evaluate.job import main

if __name__ == "__main__":
    sys.exit(main())
