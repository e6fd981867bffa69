# The whole pipeline on a cluster from one file, tiny budgets (minutes on 2 CPUs): a user library in its own image,
# a sweep over it, a PretrainJob that curates the sweep's reference runs, pretrains a tiny model on one node and
# evaluates it. By hand on the local cluster (README, "Kubernetes"):
#   ldmctl library build -f examples/k8s/pipeline.yaml --registry ldm.local --base local
#   kubectl apply -n ldm-system -f examples/k8s/pipeline.yaml
#   kubectl get -n ldm-system envlib,sweep,refrun,ptjob -w
# Storage: the chart's storage.uri (no spec.storage here); the report lands in <uri>/models/tiny-ldm/eval/tiny-ldm/report/.
apiVersion: ldm.dev/v1alpha1
kind: EnvLibrary
metadata:
  name: my-control               # not built in: its image is `ldmctl library build`'s (images.envlibRegistry)
spec:
  api: gymnasium
  python: "3.11"
  packages: ["gymnasium[classic-control]>=1.0"]
  envIds: [CartPole-v1, Acrobot-v1]
---
apiVersion: ldm.dev/v1alpha1
kind: CandidateSweep
metadata:
  name: tiny
spec:
  library: my-control
  envs: [CartPole-v1]
  refEnvs: [CartPole-v1]
  candidates: [C1, C8]
  budget: 300
  refBudget: 2048
  numEnvs: 1
  seeds: [0]
  topN: 1
  maxRefEnvs: 1
  parallelism: 2
  curation: {finalPolicyCheck: false}
---
apiVersion: ldm.dev/v1alpha1
kind: PretrainJob
metadata:
  name: tiny-ldm
spec:
  sweeps: [tiny]                  # curated into `dataset` once the sweep succeeded
  dataset: ./ldm-store/datasets/tiny-ldm/manifest.json   # relative: under the chart's storage.uri
  output: ./ldm-store/models/tiny-ldm
  preset: tiny
  context: 16
  steps: 4
  batchSize: 4
  checkpointEvery: 2
  nodes: 1                       # one node: a Job (more nodes: a PyTorchJob)
  gpusPerNode: 0
  evaluation: {rollouts: 1, episodes: 1, maxStepsPerEpisode: 20}
