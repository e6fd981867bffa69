apiVersion: v2
name: ldm
description: LDM operator — EnvLibrary, CandidateSweep, RefPolicyRun and PretrainJob custom resources on Kubernetes
type: application
version: 0.1.0
appVersion: "0.1.0"
kubeVersion: ">=1.29.0-0"
keywords: [reinforcement-learning, operator, kopf, pytorch]
