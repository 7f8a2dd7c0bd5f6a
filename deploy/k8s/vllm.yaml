# The policy: vLLM serving the HyperEyes checkpoint on one GPU, started by the same
# deploy/vllm/serve.sh as docker-compose (kustomization.yaml makes it the vllm-serve
# ConfigMap). Settings: vllm-config in config.yaml. More GPUs per server: raise
# nvidia.com/gpu and TENSOR_PARALLEL_SIZE together; more servers: `replicas`, with a
# ReadOnlyMany volume (or one per replica) holding the checkpoint.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vllm
  labels:
    app.kubernetes.io/name: vllm
    app.kubernetes.io/component: policy
    app.kubernetes.io/part-of: hypereyes
spec:
  replicas: 1
  revisionHistoryLimit: 3
  # One GPU, one volume: the old pod goes before the new one starts.
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: vllm
  template:
    metadata:
      labels:
        app.kubernetes.io/name: vllm
        app.kubernetes.io/component: policy
        app.kubernetes.io/part-of: hypereyes
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        # The model volume is writable by that group (downloads into HF_HOME).
        fsGroup: 1000
        seccompProfile:
          type: RuntimeDefault
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: vllm
          image: vllm/vllm-openai:v0.18.0
          imagePullPolicy: IfNotPresent
          # The image's entrypoint is `vllm serve`; serve.sh builds that command line itself.
          command: ["/bin/bash", "/deploy/vllm/serve.sh"]
          ports:
            - name: http
              containerPort: 8000
          envFrom:
            - configMapRef:
                name: vllm-config
            # HF_TOKEN, for a gated or private checkpoint.
            - secretRef:
                name: hypereyes-vllm
                optional: true
          env:
            # serve.sh makes it vLLM's --api-key: the workers' calls carry it.
            - name: HYPEREYES_SERVICE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: hypereyes-service
                  key: HYPEREYES_SERVICE_TOKEN
            # vLLM, PyTorch and Triton keep caches and compiled kernels under HOME.
            - name: HOME
              value: /home/vllm
          resources:
            requests:
              cpu: "4"
              memory: 32Gi
              nvidia.com/gpu: 1
            limits:
              memory: 96Gi
              nvidia.com/gpu: 1
          # Loading (or first downloading) the weights takes minutes: up to 30 here.
          startupProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 10
            failureThreshold: 180
          livenessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 4
          readinessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 2
          securityContext:
            allowPrivilegeEscalation: false
            # Not read-only: vLLM and its libraries write compiled kernels and caches in
            # places not all configurable.
            readOnlyRootFilesystem: false
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: serve-script
              mountPath: /deploy/vllm
              readOnly: true
            - name: models
              mountPath: /models
            - name: home
              mountPath: /home/vllm
            # Shared memory between tensor-parallel workers.
            - name: dshm
              mountPath: /dev/shm
      volumes:
        - name: serve-script
          configMap:
            name: vllm-serve
            defaultMode: 0555
        # The checkpoint. A PersistentVolumeClaim (below); on a single GPU node a hostPath
        # of a pre-staged checkpoint also works:
        #   hostPath: {path: /srv/checkpoints, type: Directory}
        - name: models
          persistentVolumeClaim:
            claimName: vllm-models
        - name: home
          emptyDir:
            sizeLimit: 20Gi
        - name: dshm
          emptyDir:
            medium: Memory
            sizeLimit: 16Gi
---
# The checkpoint (about 60 GB in BF16) and the Hugging Face cache.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: vllm-models
  labels:
    app.kubernetes.io/name: vllm
    app.kubernetes.io/part-of: hypereyes
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 200Gi
---
apiVersion: v1
kind: Service
metadata:
  name: vllm
  labels:
    app.kubernetes.io/name: vllm
    app.kubernetes.io/part-of: hypereyes
spec:
  selector:
    app.kubernetes.io/name: vllm
  ports:
    - name: http
      port: 8000
      targetPort: http
