# A batch of furnaces as a DaskJob: the operator starts a cluster, runs `furnace batch` in the
# job pod with DASK_SCHEDULER_ADDRESS pointing at it, and tears the cluster down afterwards.
# Needs the secret furnace-s3, the config map furnace-jobs (deploy/kubernetes/jobs/) and the
# claim furnace-results (results-pvc.yaml): see README.md.
apiVersion: kubernetes.dask.org/v1
kind: DaskJob
metadata:
  name: furnace-batch
spec:
  job:
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001  # the results claim is writable by the service's user
      containers:
        - name: job
          image: furnace-wall:0.1.0
          imagePullPolicy: IfNotPresent
          # job files read-only from the config map; the summary to the results claim
          args: ["batch", "/srv/jobs/manifest.toml", "--summary", "/srv/results/summary.json"]
          env:
            - name: FURNACE_NO_PROGRESS
              value: "1"
          envFrom:
            - secretRef:
                name: furnace-s3
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {cpu: "1", memory: 2Gi}
          volumeMounts:
            - name: jobs
              mountPath: /srv/jobs
              readOnly: true
            - name: results
              mountPath: /srv/results
      volumes:
        - name: jobs
          # a config map is flat: items give its keys their paths (bf2/job.toml, as the manifest names it)
          configMap:
            name: furnace-jobs
            items:
              - key: manifest.toml
                path: manifest.toml
              - key: bf2-job.toml
                path: bf2/job.toml
        - name: results
          persistentVolumeClaim:
            claimName: furnace-results
  cluster:
    spec:
      worker:
        replicas: 4
        spec:
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
          containers:
            - name: worker
              image: furnace-wall:0.1.0
              imagePullPolicy: IfNotPresent
              command: ["dask", "worker", "--name", "$(DASK_WORKER_NAME)", "--nthreads", "1"]
              env:
                - name: NUMBA_NUM_THREADS
                  value: "1"
                - name: ZARR_THREADING__MAX_WORKERS
                  value: "1"
              envFrom:
                - secretRef:
                    name: furnace-s3
              resources:
                requests: {cpu: "1", memory: 3Gi}
                limits: {cpu: "1", memory: 4Gi}
      scheduler:
        spec:
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
          containers:
            - name: scheduler
              image: furnace-wall:0.1.0
              imagePullPolicy: IfNotPresent
              command: ["dask", "scheduler"]
              ports:
                - name: tcp-comm
                  containerPort: 8786
                  protocol: TCP
                - name: http-dashboard
                  containerPort: 8787
                  protocol: TCP
        service:
          type: ClusterIP
          selector:
            dask.org/cluster-name: furnace-batch
            dask.org/component: scheduler
          ports:
            - name: tcp-comm
              protocol: TCP
              port: 8786
              targetPort: tcp-comm
            - name: http-dashboard
              protocol: TCP
              port: 8787
              targetPort: http-dashboard
