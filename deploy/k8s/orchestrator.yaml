# Orchestrator workers (README, "Orchestrator"): they run from the Redis stream hx:{runs}
# (consumer group `workers`); /healthz, /readyz and /metrics on 8091. Scaled by KEDA on
# the stream: the ScaledObject below makes and owns their HorizontalPodAutoscaler.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: orchestrator
  labels:
    app.kubernetes.io/name: orchestrator
    app.kubernetes.io/component: worker
    app.kubernetes.io/part-of: hypereyes
spec:
  # No `replicas`: KEDA owns it (2 to 20).
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: orchestrator
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 25%
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: orchestrator
        app.kubernetes.io/component: worker
        app.kubernetes.io/part-of: hypereyes
    spec:
      automountServiceAccountToken: false
      # On SIGTERM a worker lets its runs finish for ORCH_DRAIN_TIMEOUT_S (30 s), then hands
      # the rest to another worker: give it that and a margin.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        # The image's user `nobody`; a number, so the kubelet can check it is not root.
        runAsUser: 65534
        runAsGroup: 65534
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: orchestrator
          image: hypereyes-orchestrator:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8091
          envFrom:
            - configMapRef:
                name: hypereyes-config
            # REDIS_URL with the ACL user and its password.
            - secretRef:
                name: hypereyes-redis
            # HYPEREYES_SERVICE_TOKEN: what the internal APIs require and their callers send.
            - secretRef:
                name: hypereyes-service
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              cpu: "2"
              # ORCH_CONCURRENCY (32) runs at once, each with its image and crops.
              memory: 2Gi
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          # Ready: Redis answers and the worker renews its runs.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
---
# For Prometheus (servicemonitor.yaml) only: nothing calls the workers.
apiVersion: v1
kind: Service
metadata:
  name: orchestrator
  labels:
    app.kubernetes.io/name: orchestrator
    app.kubernetes.io/part-of: hypereyes
    hypereyes.io/metrics: "true"
spec:
  selector:
    app.kubernetes.io/name: orchestrator
  ports:
    - name: http
      port: 8091
      targetPort: http
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: orchestrator
  labels:
    app.kubernetes.io/name: orchestrator
    app.kubernetes.io/part-of: hypereyes
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: orchestrator
---
# KEDA (keda.sh, installed separately) scales the workers on the run stream, two ways,
# taking the larger: runs taken and not finished (the PEL, XPENDING) against 24 per worker
# (three quarters of ORCH_CONCURRENCY), and runs no worker has taken yet (the group's lag,
# XINFO GROUPS; Redis 7+) against 8 per worker. The KEDA operator runs in another
# namespace, so the Redis address is the Service's full name; it signs in as the services
# do, with the ACL user of the hypereyes-redis Secret (TriggerAuthentication below).
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: orchestrator
  labels:
    app.kubernetes.io/name: orchestrator
    app.kubernetes.io/part-of: hypereyes
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: orchestrator
  minReplicaCount: 2
  maxReplicaCount: 20
  pollingInterval: 15
  cooldownPeriod: 300
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleDown:
          # A worker stopping drains its runs (45 s): one at a time, slowly.
          stabilizationWindowSeconds: 300
          policies:
            - type: Pods
              value: 1
              periodSeconds: 60
  triggers:
    - type: redis-streams
      name: runs-in-progress
      metadata:
        address: redis.hypereyes.svc.cluster.local:6379
        stream: "hx:{runs}"
        consumerGroup: workers
        pendingEntriesCount: "24"
      authenticationRef:
        name: hypereyes-redis
    - type: redis-streams
      name: runs-waiting
      metadata:
        address: redis.hypereyes.svc.cluster.local:6379
        stream: "hx:{runs}"
        consumerGroup: workers
        lagCount: "8"
      authenticationRef:
        name: hypereyes-redis
---
# The Redis credentials KEDA's redis-streams scaler signs in with: the ACL user and its
# password, from the Secret the services read theirs from.
apiVersion: keda.sh/v1alpha1
kind: TriggerAuthentication
metadata:
  name: hypereyes-redis
  labels:
    app.kubernetes.io/name: orchestrator
    app.kubernetes.io/part-of: hypereyes
spec:
  secretTargetRef:
    - parameter: username
      name: hypereyes-redis
      key: REDIS_USERNAME
    - parameter: password
      name: hypereyes-redis
      key: REDIS_PASSWORD
