#!/usr/bin/env bash
# Reconstruct many scan folders as one Slurm job array: task N runs `rig reconstruct` on the
# N-th line of a list file of scan folders on shared storage (see docs/cluster.md).
#
#   mkdir -p logs
#   sbatch --array=1-$(wc -l < scans.txt)%8 --export=ALL,RIG_SCAN_LIST=$PWD/scans.txt \
#       docs/slurm/reconstruct-array.sbatch
#
# The same script runs one task of the Kubernetes Indexed Job (docs/k8s/reconstruct-job.yaml):
# there the 0-based $JOB_COMPLETION_INDEX picks the line instead of $SLURM_ARRAY_TASK_ID.
#
# Environment:
#   RIG_SCAN_LIST          the list file: one scan folder per line; blank lines and lines
#                          starting with # are skipped (they still take an array index, so line
#                          numbers stay array indices); relative folders are relative to the
#                          list file's folder
#   RIG_BIN                the rig binary (default: rig on PATH); a reconstruction-only build
#                          is enough: `cargo build --release --locked --no-default-features`
#                          (no camera backends; needs the Rust toolchain only, see docs/cluster.md)
#   RIG_RECONSTRUCT_ARGS   extra arguments for rig reconstruct (e.g. "--device wgpu")
#
# A folder whose reconstruction already finished (recon/mesh.ply and recon/metrics.json) is
# skipped, so resubmitting the whole array only runs what is left; an interrupted one resumes
# from its checkpoint (rig reconstruct's default).
#
#SBATCH --job-name=rig-reconstruct
#SBATCH --array=1-1
#SBATCH --gres=gpu:1
#SBATCH --cpus-per-task=8
#SBATCH --mem=32G
#SBATCH --time=06:00:00
#SBATCH --output=logs/%x-%A_%a.out
#SBATCH --requeue
set -euo pipefail

list=${RIG_SCAN_LIST:-scans.txt}
rig_bin=${RIG_BIN:-rig}

if [ -n "${SLURM_ARRAY_TASK_ID:-}" ]; then
  line_number=$SLURM_ARRAY_TASK_ID
  task="slurm-${SLURM_ARRAY_JOB_ID:-local}_${SLURM_ARRAY_TASK_ID}"
elif [ -n "${JOB_COMPLETION_INDEX:-}" ]; then
  line_number=$((JOB_COMPLETION_INDEX + 1))
  task="k8s-${HOSTNAME:-pod}_${JOB_COMPLETION_INDEX}"
else
  echo "error: neither SLURM_ARRAY_TASK_ID nor JOB_COMPLETION_INDEX is set: run this as an array task" >&2
  exit 2
fi
if [ ! -r "$list" ]; then
  echo "error: the scan list $list cannot be read (set RIG_SCAN_LIST)" >&2
  exit 2
fi
lines=$(wc -l < "$list")
entry=$(sed -n "${line_number}p" "$list")
if [ "$line_number" -gt "$lines" ] && [ -z "$entry" ]; then
  echo "error: task $line_number, but $list has only $lines line(s): the array is longer than the list" >&2
  exit 2
fi
# Surrounding blanks are not part of a folder name.
entry=$(printf '%s' "$entry" | sed -e 's/^[[:space:]]*//' -e 's/[[:space:]]*$//')
case "$entry" in
  "" | "#"*)
    echo "$list:$line_number: blank or comment, nothing to do"
    exit 0
    ;;
esac
case "$entry" in
  /*) scan=$entry ;;
  *) scan=$(cd "$(dirname "$list")" && pwd)/$entry ;;
esac
if [ ! -f "$scan/scan.toml" ]; then
  echo "error: $list:$line_number: $scan is not a scan folder (no scan.toml)" >&2
  exit 1
fi
if [ -f "$scan/recon/mesh.ply" ] && [ -f "$scan/recon/metrics.json" ]; then
  echo "$list:$line_number: $scan is already reconstructed; skipped"
  exit 0
fi

mkdir -p "$scan/recon"
log="$scan/recon/$task.log"
echo "$list:$line_number: reconstructing $scan on $(hostname) (log: $log)"
# JSON log lines: one record per stage and progress step, readable by machines afterwards.
# RIG_RECONSTRUCT_ARGS is split into words on purpose.
# Errexit is off around the pipeline so a failure is reported here, with its status.
set +e
# shellcheck disable=SC2086
"$rig_bin" --log json reconstruct "$scan" ${RIG_RECONSTRUCT_ARGS:-} 2>&1 | tee -a "$log"
status=${PIPESTATUS[0]}
set -e
if [ "$status" -ne 0 ]; then
  echo "error: $list:$line_number: rig reconstruct $scan failed with status $status (see $log)" >&2
  exit "$status"
fi
if [ ! -f "$scan/recon/mesh.ply" ] || [ ! -f "$scan/recon/metrics.json" ]; then
  echo "error: $list:$line_number: rig reconstruct exited 0 but $scan/recon lacks mesh.ply or metrics.json" >&2
  exit 1
fi
echo "$list:$line_number: done: $scan/recon/mesh.ply"
