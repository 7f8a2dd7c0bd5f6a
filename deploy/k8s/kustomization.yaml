# HyperEyes Serve on Kubernetes. Needs: the NVIDIA device plugin (nvidia.com/gpu), KEDA
# (orchestrator autoscaling), the Prometheus Operator (ServiceMonitor), metrics-server
# (CPU autoscaling), an ingress controller (ingress.yaml), a CNI that enforces
# NetworkPolicy (networkpolicy.yaml), a Redis 7+ with the ACL user (redis.yaml), the images built from the Dockerfiles and
# pushed (`kustomize edit set image hypereyes-gateway=<registry>/hypereyes-gateway:<tag>`,
# same for hypereyes-orchestrator and hypereyes-search), and the Secrets of
# secret.example.yaml (not listed here: it is a template, never applied).
#
# vLLM's launch script is deploy/vllm/serve.sh, outside this folder, so kustomize has to
# be allowed to read it:
#
#   kubectl kustomize --load-restrictor LoadRestrictionsNone deploy/k8s | kubectl apply -f -
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: hypereyes
resources:
  - namespace.yaml
  - config.yaml
  - redis.yaml
  - gateway.yaml
  - orchestrator.yaml
  - search-adapter.yaml
  - vllm.yaml
  - servicemonitor.yaml
  - networkpolicy.yaml
  - ingress.yaml
configMapGenerator:
  # The same script docker-compose runs; its content hash is in the name, so a change
  # rolls the vLLM pod.
  - name: vllm-serve
    files:
      - serve.sh=../vllm/serve.sh
