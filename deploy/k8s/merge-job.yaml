# Merge the shards of deploy/k8s/fleet-job.yaml into $OUT/merged (the files a
# single run writes). Apply once that Job has completed.
apiVersion: batch/v1
kind: Job
metadata:
  name: bev-batch-merge
spec:
  backoffLimit: 2
  template:
    spec:
      restartPolicy: Never
      containers:
        - name: merge
          image: registry.example.org/bev-batch:latest
          workingDir: /work
          env:
            - name: SHARDS
              value: "8"
            - name: OUT
              value: /shared/bev-batch/fleet_helsinki
          command: ["/bin/bash", "-c"]
          args:
            - |
              set -u
              shards=()
              for ((i = 0; i < SHARDS; i++)); do shards+=("$OUT/shard-$i-of-$SHARDS"); done
              status=0
              bev-batch merge "${shards[@]}" --out "$OUT/merged" || status=$?
              [ "$status" -eq 0 ] || [ "$status" -eq 3 ]
          resources:
            requests: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - {name: shared, mountPath: /shared}
      volumes:
        - name: shared
          persistentVolumeClaim:
            claimName: bev-batch-shared
