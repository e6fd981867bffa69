"""Work unit: one trial of a CandidateSweep (train a candidate on an env, store its episode returns).

    python jobs/trial.py --resource sweep.yaml|'{json}' --unit '{"env_id": ..., "candidate": ..., "seed": ...}'

The unit is a `ldm_core.pipeline.plan.TrialUnit` as JSON (its `to_json()`); fields missing from it are taken
from the sweep. The result goes to `sweeps/<name>/trials/<id>.json`; a failure is recorded under
`sweeps/<name>/failed/<id>.json` with its reason, and the process exits 1.
"""

from __future__ import annotations

import argparse
import json
import sys

from ldm_core.pipeline.local import load_resource, record_failure, trial_unit
from ldm_core.pipeline.plan import TrialUnit
from ldm_core.specs import CandidateSweep


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments and run the trial."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--resource", required=True, help="CandidateSweep YAML path or JSON document")
    parser.add_argument("--unit", required=True, help="the TrialUnit as JSON")
    args = parser.parse_args(argv)
    sweep = load_resource(args.resource, CandidateSweep)
    s = sweep.spec
    given = json.loads(args.unit)
    unit = TrialUnit(sweep=sweep.metadata.name, library=s.library, env_id=given["env_id"],
                     candidate=given["candidate"], seed=int(given.get("seed", s.seeds[0])),
                     budget=int(given.get("budget", s.budget)), num_envs=int(given.get("num_envs", s.numEnvs)))
    storage = s.storage.model_dump()
    try:
        trial_unit(unit.to_json(), storage)
    except Exception as exc:
        record_failure(storage, unit.failure_key, exc)
        print(f"trial {unit.id} failed: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        return 1
    print(json.dumps({"trial": unit.id, "result": unit.key}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
