# Redis is a dependency, not part of this deployment: a managed or clustered Redis 7+
# (streams, consumer groups, XINFO lag for KEDA). This Service gives it the in-cluster
# name `redis` (REDIS_URL in config.yaml); point externalName at your Redis's DNS name.
# Runs live there: run it durable, as compose does (`appendonly yes`, `appendfsync
# everysec`: a crash loses at most about a second of writes); on a managed Redis, turn on
# its AOF persistence.
apiVersion: v1
kind: Service
metadata:
  name: redis
  labels:
    app.kubernetes.io/part-of: hypereyes
    app.kubernetes.io/name: redis
spec:
  type: ExternalName
  externalName: redis.example.internal
  ports:
    - name: redis
      port: 6379
