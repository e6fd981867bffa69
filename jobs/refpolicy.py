"""Work unit: one RefPolicyRun (train, record every transition, relabel, write shards and the manifest).

    python jobs/refpolicy.py --resource run.yaml|'{json}'

Skips the work when the run's manifest already exists. Prints a JSON summary line; exits 1 on failure
(the reason also goes to `runs/<id>/failed.json`).
"""

from __future__ import annotations

import argparse
import json
import sys

from ldm_core.autorl.refrun import ref_run_id
from ldm_core.data.shards import run_prefix
from ldm_core.pipeline.local import load_resource, record_failure, run_refpolicy
from ldm_core.specs import RefPolicyRun


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments and run the reference run."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--resource", required=True, help="RefPolicyRun YAML path or JSON document")
    args = parser.parse_args(argv)
    run = load_resource(args.resource, RefPolicyRun)
    s = run.spec
    try:
        summary = run_refpolicy(run)
    except Exception as exc:
        key = f"{run_prefix(ref_run_id(s.library, s.envId, s.candidate, s.seed, s.budget, s.numEnvs))}failed.json"
        record_failure(s.storage.model_dump(), key, exc)
        print(f"run failed: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 1
    print(json.dumps(summary, default=str), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
