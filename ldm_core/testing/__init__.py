"""Test kits, declared: what the tests and the benches (`ldmctl bench …`) build on, never the pipeline itself.

    emulator      a Kubernetes API emulator (kmock) on a thread, a small JSON client and the real operator process
    sample_data   small datasets recorded from real Gymnasium envs, in the real shard format

Nothing outside `ldm_core.bench` and the tests imports this package (tests/unit/test_walls.py).
"""
