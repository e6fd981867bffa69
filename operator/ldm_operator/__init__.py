"""The LDM Kopf operator: `kopf run -m ldm_operator` or `python -m ldm_operator` (PYTHONPATH=operator).

It decides only *where* each work unit runs (Jobs, Kubeflow TrainJobs or PyTorchJobs, child RefPolicyRuns); what runs
next is planned by `ldm_core`.
"""

from ldm_operator import handlers  # noqa: F401  (registers the handlers with Kopf)
