# The search adapter (README, "Search adapter"): its search API on port 8090 (inside the
# cluster, behind the service token), its public listener on 8089 (signed image links
# and nothing else: the Ingress routes /v1/images/ there, for SerpAPI). Scaled on CPU (2 to
# 10): the upstream cap (SEARCH_MAX_INFLIGHT, 64) is global, held in Redis.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: search-adapter
  labels:
    app.kubernetes.io/name: search-adapter
    app.kubernetes.io/component: tools
    app.kubernetes.io/part-of: hypereyes
spec:
  # No `replicas`: the HorizontalPodAutoscaler below owns it.
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: search-adapter
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 25%
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: search-adapter
        app.kubernetes.io/component: tools
        app.kubernetes.io/part-of: hypereyes
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        # The image's user `nobody`; a number, so the kubelet can check it is not root.
        runAsUser: 65534
        runAsGroup: 65534
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: search-adapter
          image: hypereyes-search:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8090
            - name: public
              containerPort: 8089
          envFrom:
            - configMapRef:
                name: hypereyes-config
            # REDIS_URL with the ACL user and its password.
            - secretRef:
                name: hypereyes-redis
            # HYPEREYES_SERVICE_TOKEN: what the internal APIs require and their callers send.
            - secretRef:
                name: hypereyes-service
            # SEARCH_URL_SIGNING_KEY (the same on every replica) and SERPAPI_API_KEY.
            - secretRef:
                name: hypereyes-search
          resources:
            requests:
              cpu: 250m
              memory: 256Mi
            limits:
              cpu: "1"
              # A request body may be 64 MB of images.
              memory: 1Gi
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          # Ready: Redis answers.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            preStop:
              sleep:
                seconds: 5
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
apiVersion: v1
kind: Service
metadata:
  name: search-adapter
  labels:
    app.kubernetes.io/name: search-adapter
    app.kubernetes.io/part-of: hypereyes
    hypereyes.io/metrics: "true"
spec:
  selector:
    app.kubernetes.io/name: search-adapter
  ports:
    - name: http
      port: 8090
      targetPort: http
---
# The public listener alone, for the Ingress: no search, no metrics (docs/security.md).
apiVersion: v1
kind: Service
metadata:
  name: search-adapter-public
  labels:
    app.kubernetes.io/name: search-adapter
    app.kubernetes.io/part-of: hypereyes
spec:
  selector:
    app.kubernetes.io/name: search-adapter
  ports:
    - name: public
      port: 8089
      targetPort: public
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: search-adapter
  labels:
    app.kubernetes.io/name: search-adapter
    app.kubernetes.io/part-of: hypereyes
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: search-adapter
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: search-adapter
  labels:
    app.kubernetes.io/name: search-adapter
    app.kubernetes.io/part-of: hypereyes
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: search-adapter
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
