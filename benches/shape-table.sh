#!/usr/bin/env bash
# Shape accuracy over meshes × materials: Chamfer, F-score at 0.5 mm and normal error of the
# reconstruction (one row per configuration) beside the visual hull's, on simulator scans.
# Builds nothing: give it a rig binary (run it twice, with the binaries of two commits, for a
# before/after table; the renders are kept in WORK_DIR and reused, so both see the same scans).
#
#   benches/shape-table.sh RIG_BINARY [-- extra `rig reconstruct` options]
#
# Settings (environment):
#   MESHES     OBJ/PLY files (default: the two shared meshes, ../shared/data/meshes/*.obj)
#   MATERIALS  `rig sim render --material` presets (default: diffuse glossy anisotropic
#              brushed-metal)
#   CONFIGS    any of default (the CNN prior), robust (`--ps robust`) and paper
#              (`rig reconstruct --paper`); default: "default"
#   SCAN       render options (default: "--views 8 --lights 24 --width 200 --height 160")
#   WORK_DIR   where scans and results go (default: a new folder under /tmp)
#
# Example, the reduced table on a CPU in about an hour a row-pair:
#   cargo build --release && benches/shape-table.sh target/release/rig -- --iters 400
set -euo pipefail

rig=${1:?usage: $0 RIG_BINARY [-- rig reconstruct options]}
shift
[ "${1:-}" = "--" ] && shift
extra=("$@")
here=$(cd "$(dirname "$0")/.." && pwd)
meshes=${MESHES:-"$here/../shared/data/meshes/spot.obj $here/../shared/data/meshes/stanford-bunny.obj"}
materials=${MATERIALS:-"diffuse glossy anisotropic brushed-metal"}
configs=${CONFIGS:-default}
scan_options=${SCAN:-"--views 8 --lights 24 --width 200 --height 160"}
work=${WORK_DIR:-$(mktemp -d /tmp/shape-table.XXXXXX)}

[ -x "$rig" ] || { echo "$rig is not an executable rig binary" >&2; exit 2; }
command -v python3 >/dev/null || { echo "python3 is needed to read the evaluations" >&2; exit 2; }
for mesh in $meshes; do
  [ -f "$mesh" ] || { echo "mesh $mesh is absent (set MESHES)" >&2; exit 2; }
done
for config in $configs; do
  case $config in
    default | robust | paper) ;;
    *) echo "unknown configuration $config (CONFIGS: default, robust, paper)" >&2; exit 2 ;;
  esac
done
mkdir -p "$work"
echo "work folder: $work"

# The figures of one evaluation JSON: Chamfer, F-score at 0.5 mm, normal error.
figures() {
  python3 - "$1" <<'EOF'
import json, sys
e = json.load(open(sys.argv[1]))
f = e["fscore"].get("0.5", float("nan"))
n = e.get("normal_error_deg")
print(f'{e["chamfer_mm"]:8.3f} {f:6.3f} {n if n is not None else float("nan"):8.2f}')
EOF
}

printf '%-16s %-14s %-8s %8s %6s %8s %8s\n' mesh material what chamfer F@0.5 normal° seconds
for mesh in $meshes; do
  name=$(basename "${mesh%.*}")
  for material in $materials; do
    scan="$work/scans/$name-$material"
    if [ ! -f "$scan/scan.toml" ]; then
      # shellcheck disable=SC2086
      "$rig" sim render --mesh "$mesh" --material "$material" $scan_options --out "$scan" \
        >"$work/render-$name-$material.log" 2>&1 \
        || { tail -n 20 "$work/render-$name-$material.log"; exit 1; }
    fi
    hull="$work/results/$name-$material/hull"
    mkdir -p "$hull"
    if [ ! -f "$hull/eval.json" ]; then
      "$rig" hull "$scan" --out "$hull/mesh.ply" >"$hull/log" 2>&1
      "$rig" eval --mesh "$hull/mesh.ply" --dataset "$scan" --json "$hull/eval.json" >>"$hull/log" 2>&1
    fi
    printf '%-16s %-14s %-8s %s %8s\n' "$name" "$material" hull "$(figures "$hull/eval.json")" -
    for config in $configs; do
      out="$work/results/$name-$material/$config-$(basename "$rig")-$$"
      rm -rf "$out" && mkdir -p "$out"
      flags=()
      case $config in
        default) ;;
        robust) flags+=(--ps robust) ;;
        paper) flags+=(--paper) ;;
      esac
      started=$(date +%s)
      "$rig" reconstruct "$scan" --out "$out/mesh.ply" "${flags[@]}" "${extra[@]}" >"$out/log" 2>&1 \
        || { tail -n 20 "$out/log"; exit 1; }
      seconds=$(( $(date +%s) - started ))
      "$rig" eval --mesh "$out/mesh.ply" --dataset "$scan" --json "$out/eval.json" >>"$out/log" 2>&1
      printf '%-16s %-14s %-8s %s %8s\n' "$name" "$material" "$config" "$(figures "$out/eval.json")" "$seconds"
    done
  done
done
