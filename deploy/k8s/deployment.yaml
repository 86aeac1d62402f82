# The OrbitGrasp service on Kubernetes: `kubectl apply -k deploy/k8s`.
# One model per pod; scale with replicas (or an autoscaler on orbitgrasp_queue_depth).
# For GPUs: image orbitgrasp:cuda, ORBITGRASP_DEVICE=cuda and a `nvidia.com/gpu: 1` limit.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: orbitgrasp
  labels:
    app.kubernetes.io/name: orbitgrasp
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: orbitgrasp
  template:
    metadata:
      labels:
        app.kubernetes.io/name: orbitgrasp
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # Longer than the service's graceful shutdown (30 s) plus the preStop pause.
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: orbitgrasp
          image: orbitgrasp:cpu
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
            - name: grpc
              containerPort: 50051
          env:
            - name: ORBITGRASP_HOST
              value: 0.0.0.0
            - name: ORBITGRASP_GRPC_PORT
              value: "50051"
            - name: ORBITGRASP_DEVICE
              value: cpu
            - name: ORBITGRASP_LOG_FORMAT
              value: json
            - name: ORBITGRASP_TORCH_THREADS
              value: "2"
            - name: XDG_CACHE_HOME
              value: /tmp/cache
            - name: ORBITGRASP_TOKEN
              valueFrom:
                secretKeyRef:
                  name: orbitgrasp
                  key: token
                  optional: true
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 3Gi
          # The model loads and warms up before /readyz answers 200.
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            failureThreshold: 36
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            preStop:
              # Let the endpoints controller stop routing here before SIGTERM.
              sleep:
                seconds: 5
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir: {}
