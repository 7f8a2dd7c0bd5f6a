# Everything of HyperEyes Serve lives in this namespace (kustomization.yaml sets it on
# every resource; change both together, and the Redis address in orchestrator.yaml).
apiVersion: v1
kind: Namespace
metadata:
  name: hypereyes
  labels:
    app.kubernetes.io/part-of: hypereyes
    # Our containers run as non-root, read-only, without privileges.
    pod-security.kubernetes.io/enforce: restricted
