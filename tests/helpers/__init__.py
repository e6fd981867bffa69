"""Helpers shared by test modules of several tiers (`from helpers.<module> import …`: tests/ is on sys.path,
as the directory of the root conftest.py)."""
