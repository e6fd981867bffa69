"""Work unit: probe one EnvLibrary (enumerate, check_env each env remotely, write its catalog).

    python jobs/probe.py --resource lib.yaml|'{json}' [--max N] [--isolation MODE]

Prints the summary as one JSON line; exits 1 when the library itself failed (e.g. its venv did not install).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ldm_core.envs.probe import probe_library, summarize
from ldm_core.specs import EnvLibrary, SpecError, load_documents, parse_document


def load_resource(value: str) -> EnvLibrary:
    """The EnvLibrary named by a file path or given inline as JSON."""
    docs = load_documents(value) if Path(value).is_file() else [parse_document(json.loads(value), "--resource")]
    libs = [d for d in docs if isinstance(d, EnvLibrary)]
    if len(libs) != 1:
        raise SpecError(f"--resource: expected one EnvLibrary, found {len(libs)}")
    return libs[0]


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments, probe, print the summary."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--resource", required=True, help="EnvLibrary YAML path or JSON document")
    parser.add_argument("--max", type=int, default=None, help="check at most this many envs")
    parser.add_argument("--isolation", default=None, help="inprocess, subprocess or venv")
    parser.add_argument("--store", default=None, help="storage URI (default: the resource's spec.storage.uri)")
    args = parser.parse_args(argv)
    summary = summarize(probe_library(load_resource(args.resource), args.store, args.max, args.isolation))
    print(json.dumps(summary), flush=True)
    return 1 if summary["error"] else 0


if __name__ == "__main__":
    sys.exit(main())
