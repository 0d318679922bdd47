# Reconstruct many scan folders as one Kubernetes Indexed Job: pod i runs `rig reconstruct` on
# line i+1 of /scans/scans.txt, on a PersistentVolumeClaim that holds the scans, the list, the
# rig binary and the task script (docs/cluster.md has the steps). The binary is the
# reconstruction-only build, `cargo build --release --locked --no-default-features` (no camera
# backends, so it needs the Rust toolchain and nothing else to build).
#
#   kubectl apply -f docs/k8s/reconstruct-job.yaml
#   kubectl get pods -l job-name=rig-reconstruct
#
# Set `completions` to the number of lines of scans.txt before applying
# (`wc -l < scans.txt`); `parallelism` is how many GPUs to use at once.
apiVersion: batch/v1
kind: Job
metadata:
  name: rig-reconstruct
  labels:
    app.kubernetes.io/name: mvps-rig
spec:
  completionMode: Indexed
  completions: 3
  parallelism: 2
  # Retries per scan folder, not for the whole job (Kubernetes 1.29+); a retried pod resumes
  # from the folder's checkpoint.
  backoffLimitPerIndex: 2
  maxFailedIndexes: 100
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mvps-rig
    spec:
      restartPolicy: Never
      containers:
        - name: reconstruct
          # The runtime image of docs/cluster.md (Debian with the Vulkan loader); the binary
          # and the script come from the volume, so a new rig build needs no new image.
          image: registry.example.org/mvps-rig-runtime:bookworm
          command: ["/bin/bash", "/scans/bin/reconstruct-array.sbatch"]
          env:
            - name: RIG_SCAN_LIST
              value: /scans/scans.txt
            - name: RIG_BIN
              value: /scans/bin/rig
            - name: RIG_RECONSTRUCT_ARGS
              value: "--device wgpu"
            # The NVIDIA container runtime exposes the Vulkan driver (which wgpu uses) only
            # with the graphics capability.
            - name: NVIDIA_DRIVER_CAPABILITIES
              value: compute,utility,graphics
          resources:
            requests:
              cpu: "8"
              memory: 32Gi
            limits:
              memory: 32Gi
              nvidia.com/gpu: 1
          volumeMounts:
            - name: scans
              mountPath: /scans
      volumes:
        - name: scans
          persistentVolumeClaim:
            claimName: rig-scans
