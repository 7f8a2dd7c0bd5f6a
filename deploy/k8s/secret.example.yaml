# EXAMPLE ONLY: not in kustomization.yaml, never apply it as it is. The Secrets the
# Deployments read, with placeholders (REPLACE_ME…): create the real ones from your secret
# manager, or copy this file outside the repository, fill it in and `kubectl apply -n
# hypereyes -f` it. A key you don't use is left out: an empty value is refused.
#
#   kubectl -n hypereyes create secret generic hypereyes-gateway \
#     --from-literal=HYPEREYES_API_KEYS="$(printf %s "$KEY" | sha256sum | cut -d' ' -f1)"
#   kubectl -n hypereyes create secret generic hypereyes-search \
#     --from-literal=SEARCH_URL_SIGNING_KEY="$(openssl rand -hex 32)" \
#     --from-literal=SERPAPI_API_KEY="$SERPAPI_API_KEY"
apiVersion: v1
kind: Secret
metadata:
  name: hypereyes-gateway
type: Opaque
stringData:
  # Required: comma-separated sha256 hex digests of the accepted API keys.
  HYPEREYES_API_KEYS: REPLACE_ME_WITH_SHA256_HEX_DIGESTS
---
apiVersion: v1
kind: Secret
metadata:
  name: hypereyes-search
type: Opaque
stringData:
  # Required with more than one replica: the same HMAC key on every one (≥ 16 characters).
  SEARCH_URL_SIGNING_KEY: REPLACE_ME_WITH_32_RANDOM_BYTES_HEX
  # Optional: web search through SerpAPI (the local demo corpus without it).
  SERPAPI_API_KEY: REPLACE_ME_WITH_SERPAPI_KEY_OR_DELETE_THIS_LINE
---
# Optional (every service): a REDIS_URL with credentials, e.g. rediss://user:pass@host:6380/0.
apiVersion: v1
kind: Secret
metadata:
  name: hypereyes-redis
type: Opaque
stringData:
  REDIS_URL: REPLACE_ME_WITH_REDIS_URL_OR_DELETE_THIS_SECRET
---
# Optional (vLLM): a Hugging Face token, for a gated or private checkpoint.
apiVersion: v1
kind: Secret
metadata:
  name: hypereyes-vllm
type: Opaque
stringData:
  HF_TOKEN: REPLACE_ME_WITH_HF_TOKEN_OR_DELETE_THIS_SECRET
