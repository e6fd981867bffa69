"""`python -m ldm_core.cli …`: the same as the `ldmctl` console script, in this interpreter (how the trainer starts
`ldmctl internal progress-eval`, whatever is on PATH)."""

from ldm_core.cli import main

main()
