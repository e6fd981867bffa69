# The controllers' pods as the `restricted` Pod Security Standard admits them (a JSON 6902 patch on each
# Deployment: the upstream manifests leave out some or all of it).
- op: add
  path: /spec/template/spec/securityContext
  value: {runAsNonRoot: true, seccompProfile: {type: RuntimeDefault}}
- op: add
  path: /spec/template/spec/containers/0/securityContext
  value: {allowPrivilegeEscalation: false, readOnlyRootFilesystem: true, capabilities: {drop: [ALL]}}
