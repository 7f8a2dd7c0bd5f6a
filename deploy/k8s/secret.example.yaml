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
#   kubectl -n hypereyes create secret generic hypereyes-service \
#     --from-literal=HYPEREYES_SERVICE_TOKEN="$(openssl rand -hex 32)"
#   password=$(openssl rand -hex 32)    # the ACL user's, set on your Redis too
#   kubectl -n hypereyes create secret generic hypereyes-redis \
#     --from-literal=REDIS_URL="redis://hypereyes:$password@redis:6379/0" \
#     --from-literal=REDIS_USERNAME=hypereyes --from-literal=REDIS_PASSWORD="$password"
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
# Required (every service): REDIS_URL with the ACL user and its password (rediss:// for
# TLS, e.g. rediss://hypereyes:PASSWORD@redis:6380/0); the same user and password apart,
# for KEDA's scaler (docs/security.md#redis). Its ACL: deploy/redis/start.sh.
apiVersion: v1
kind: Secret
metadata:
  name: hypereyes-redis
type: Opaque
stringData:
  REDIS_URL: REPLACE_ME_WITH_REDIS_URL_OF_THE_ACL_USER
  REDIS_USERNAME: REPLACE_ME_WITH_THE_ACL_USER_hypereyes
  REDIS_PASSWORD: REPLACE_ME_WITH_ITS_PASSWORD
---
# Required (the orchestrator, the search adapter, vLLM): the token the internal APIs
# require and their callers send; during a rotation two, comma-separated.
apiVersion: v1
kind: Secret
metadata:
  name: hypereyes-service
type: Opaque
stringData:
  HYPEREYES_SERVICE_TOKEN: REPLACE_ME_WITH_32_RANDOM_BYTES_HEX
---
# Optional (vLLM): a Hugging Face token, for a gated or private checkpoint.
apiVersion: v1
kind: Secret
metadata:
  name: hypereyes-vllm
type: Opaque
stringData:
  HF_TOKEN: REPLACE_ME_WITH_HF_TOKEN_OR_DELETE_THIS_SECRET
