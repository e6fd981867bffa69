"""The LDM model: tokenizer, the model itself (`ldm`), presets, KV-cached deployment (`policy`), checkpoints.

Import the submodules directly (``from ldm_core.model.ldm import LDM``); this package imports nothing heavy.
"""
