# Who may talk to whom (docs/security.md#network-policies). Everything is denied unless a
# policy here allows it: ingress to a pod needs a rule on that pod, egress from a pod a
# rule on that pod. The namespaces let in from outside: the ingress controller's
# (ingress-nginx) and Prometheus's (monitoring): rename them to yours. Redis is outside the
# cluster (redis.yaml): egress to it is by port; narrow `to` to its address block where
# you know it. Needs a CNI that enforces NetworkPolicy (Calico, Cilium, …).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: default-deny
  labels:
    app.kubernetes.io/part-of: hypereyes
spec:
  podSelector: {}
  policyTypes: [Ingress, Egress]
---
# Every pod resolves names (Services, Redis, SerpAPI) through the cluster's DNS.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: dns
  labels:
    app.kubernetes.io/part-of: hypereyes
spec:
  podSelector: {}
  policyTypes: [Egress]
  egress:
    - to:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: kube-system
          podSelector:
            matchLabels:
              k8s-app: kube-dns
      ports:
        - {protocol: UDP, port: 53}
        - {protocol: TCP, port: 53}
---
# The gateway: clients through the ingress controller, Prometheus; it reaches Redis only.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: gateway
  labels:
    app.kubernetes.io/part-of: hypereyes
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: gateway
  policyTypes: [Ingress, Egress]
  ingress:
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: ingress-nginx
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - {protocol: TCP, port: 8080}
  egress:
    - ports:
        - {protocol: TCP, port: 6379}
---
# The workers: Prometheus scrapes them; they reach Redis, the policy and the adapter.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: orchestrator
  labels:
    app.kubernetes.io/part-of: hypereyes
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: orchestrator
  policyTypes: [Ingress, Egress]
  ingress:
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - {protocol: TCP, port: 8091}
  egress:
    - ports:
        - {protocol: TCP, port: 6379}
    - to:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: vllm
      ports:
        - {protocol: TCP, port: 8000}
    - to:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: search-adapter
      ports:
        - {protocol: TCP, port: 8090}
---
# The adapter: its search API from the workers (and Prometheus), its public listener from
# the ingress controller (SerpAPI fetching crops); it reaches Redis and SerpAPI (HTTPS to
# public addresses only).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: search-adapter
  labels:
    app.kubernetes.io/part-of: hypereyes
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: search-adapter
  policyTypes: [Ingress, Egress]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: orchestrator
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - {protocol: TCP, port: 8090}
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: ingress-nginx
      ports:
        - {protocol: TCP, port: 8089}
  egress:
    - ports:
        - {protocol: TCP, port: 6379}
    - to:
        - ipBlock:
            cidr: 0.0.0.0/0
            except: [10.0.0.0/8, 172.16.0.0/12, 192.168.0.0/16, 169.254.0.0/16]
      ports:
        - {protocol: TCP, port: 443}
---
# vLLM: the workers' calls and Prometheus; it reaches the Hugging Face hub (HTTPS to public
# addresses) for a checkpoint named by hub id, nothing inside.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: vllm
  labels:
    app.kubernetes.io/part-of: hypereyes
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: vllm
  policyTypes: [Ingress, Egress]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: orchestrator
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - {protocol: TCP, port: 8000}
  egress:
    - to:
        - ipBlock:
            cidr: 0.0.0.0/0
            except: [10.0.0.0/8, 172.16.0.0/12, 192.168.0.0/16, 169.254.0.0/16]
      ports:
        - {protocol: TCP, port: 443}
