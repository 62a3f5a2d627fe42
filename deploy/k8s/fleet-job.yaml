# A bev-batch plan as a Kubernetes Indexed Job: pod k computes shard k of N
# into a shared volume (ReadWriteMany, e.g. NFS or CephFS), then a second
# Job merges them. Apply with:
#   kubectl apply -f deploy/k8s/fleet-job.yaml          # the shards
#   kubectl wait --for=condition=complete job/bev-batch-shards --timeout=6h
#   kubectl apply -f deploy/k8s/merge-job.yaml          # the merge
# The image needs bev-batch on PATH and the repository (pipelines, models,
# data) at /work, with $BEV_BATCH_HOME prepared by `just setup` and the tiles
# by `just tiles`; replace `image:` with yours.
apiVersion: batch/v1
kind: Job
metadata:
  name: bev-batch-shards
spec:
  completionMode: Indexed
  completions: 8          # N shards; keep SHARDS below equal to it
  parallelism: 8
  # A pod that dies (node lost, OOM) is retried; the retry resumes from its
  # shard's journal and computes only what is missing.
  backoffLimitPerIndex: 3
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: shard
          image: registry.example.org/bev-batch:latest
          workingDir: /work
          env:
            - name: SHARDS
              value: "8"
            - name: PIPELINE
              value: pipelines/fleet_helsinki.yaml
            - name: OUT
              value: /shared/bev-batch/fleet_helsinki
          command: ["/bin/bash", "-c"]
          args:
            - |
              set -u
              status=0
              bev-batch run "$PIPELINE" --quiet --shard "$JOB_COMPLETION_INDEX/$SHARDS" \
                --jobs 4 --out "$OUT/shard-$JOB_COMPLETION_INDEX-of-$SHARDS" || status=$?
              # 3: finished with some failed items (kept as rows); not a pod failure.
              [ "$status" -eq 0 ] || [ "$status" -eq 3 ]
          resources:
            requests: {cpu: "4", memory: 2Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: shared, mountPath: /shared}
      volumes:
        - name: shared
          persistentVolumeClaim:
            claimName: bev-batch-shared
