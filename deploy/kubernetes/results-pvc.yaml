# Where a DaskJob's summary is written: a claim that outlives the job pod (an emptyDir would go
# with it). The stores themselves go to the object store.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: furnace-results
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 1Gi
