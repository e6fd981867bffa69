"""Kubernetes side of LDM: CRDs generated from the specs, child-manifest builders, the cluster client.

Nothing here imports `kubernetes` or `kopf` at import time; the client imports `kubernetes` when called.
"""
