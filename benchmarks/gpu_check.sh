#!/usr/bin/env bash
# The GPU path, checked end to end in a few minutes (self-contained: it makes its own data and
# its own detector weights; nothing is downloaded).
#
#   benchmarks/gpu_check.sh                      # on CUDA: oia-r50 at 1280x736
#   benchmarks/gpu_check.sh --device cpu         # the dry run: tiny model, small images
#   benchmarks/gpu_check.sh --work /tmp/gc --n 400 --model oia-r50
#
# Steps: a random-init torchvision Faster R-CNN R50-FPN state_dict as the detector weights file
# (oia-r50 only; this checks the path, not accuracy) -> synth N images -> clean -> splits ->
# train 2 epochs with --amp (images/s, peak GPU memory, every loss finite) -> features into a
# fresh cache (images/s) -> audit -> torchrun --nproc_per_node 1 (a process-group all_reduce on
# nccl, gloo on the CPU, and one --amp epoch of `bddoia train` under the launcher) -> the
# checkpoint loads, evaluates and audits with --device cpu. --amp is float16 autocast with loss
# scaling on CUDA, bfloat16 autocast in the CPU dry run; checkpoints stay float32.
# Prints one line per step and a summary; exits non-zero on the first failure.
set -euo pipefail

DEVICE=cuda
WORK=""
N=""
MODEL=""
while [[ $# -gt 0 ]]; do
  case "$1" in
    --device) DEVICE="$2"; shift 2 ;;
    --work) WORK="$2"; shift 2 ;;
    --n) N="$2"; shift 2 ;;
    --model) MODEL="$2"; shift 2 ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    *) echo "Error: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-}"
if [[ -z "$PY" ]]; then
  if [[ -x "$HERE/.venv/bin/python" ]]; then PY="$HERE/.venv/bin/python"; else PY=python3; fi
fi
if [[ "$DEVICE" == cpu* ]]; then
  MODEL="${MODEL:-tiny}"; N="${N:-60}"; SYNTH_SIZE=160x90; IMAGE_SIZE=160x96; BATCH=8
  FREEZE=(--freeze-backbone)  # features are cached only for a frozen extractor
else
  MODEL="${MODEL:-oia-r50}"; N="${N:-160}"; SYNTH_SIZE=1280x720; IMAGE_SIZE=1280x736; BATCH=4
  FREEZE=()
fi
if [[ -z "$WORK" ]]; then WORK="$(mktemp -d -t bddoia-gpu-check.XXXXXX)"; fi
mkdir -p "$WORK"
export PYTHONUNBUFFERED=1
T_START=$SECONDS

say() { echo "gpu_check: $*"; }
bddoia() { "$PY" -m bddoia_tools -q "$@"; }
elapsed() { echo $((SECONDS - $1)); }

say "device $DEVICE, model $MODEL at $IMAGE_SIZE, $N images, work $WORK"
"$PY" - "$DEVICE" <<'EOF'
import sys, torch
dev = sys.argv[1]
if dev.startswith("cuda"):
    assert torch.cuda.is_available(), "no CUDA device: run with --device cpu for the dry run"
    p = torch.cuda.get_device_properties(0)
    print(f"gpu_check: GPU {p.name}, {p.total_memory / 2**30:.1f} GiB, capability "
          f"{p.major}.{p.minor}, bf16 {torch.cuda.is_bf16_supported()}, torch {torch.__version__}, "
          f"CUDA {torch.version.cuda}, nccl {torch.cuda.nccl.version()}")
else:
    print(f"gpu_check: CPU dry run, torch {torch.__version__}")
EOF

WEIGHTS_ARGS=()
if [[ "$MODEL" == oia-r50 ]]; then
  t=$SECONDS
  "$PY" - "$WORK/frcnn_r50_random.pt" <<'EOF'
import sys, torch
from torchvision.models.detection import fasterrcnn_resnet50_fpn
torch.manual_seed(0)
m = fasterrcnn_resnet50_fpn(weights=None, weights_backbone=None)
torch.save(m.state_dict(), sys.argv[1])
EOF
  WEIGHTS_ARGS=(--detector-weights "$WORK/frcnn_r50_random.pt")
  say "detector weights (random init) in $(elapsed $t) s"
fi

t=$SECONDS
{
  bddoia synth "$WORK/synth" --n "$N" --size "$SYNTH_SIZE" --fast --force
  bddoia clean "$WORK/synth" --out "$WORK/out" --expected-size any --force
  bddoia splits "$WORK/out" --mode original --force
} > "$WORK/data.log" 2>&1 || { tail -20 "$WORK/data.log"; exit 1; }
say "data: synth, clean, splits in $(elapsed $t) s (log: $WORK/data.log)"

# train in this interpreter, so its peak GPU memory can be read afterwards
train_run() {  # $1: run folder, rest: extra train flags
  local run="$1"; shift
  "$PY" - "$run" "$@" <<'EOF'
import json, sys, time
import torch
from bddoia_tools.cli import cli
run, extra = sys.argv[1], sys.argv[2:]
t0 = time.perf_counter()
cli.main(["-q", "train", *extra, "--out", run, "--force"], prog_name="bddoia",
         standalone_mode=False)
wall = time.perf_counter() - t0
peak = torch.cuda.max_memory_allocated() / 2**20 if torch.cuda.is_available() else 0.0
s = json.load(open(f"{run}/summary.json"))
amp = json.load(open(f"{run}/config.json"))["amp"]
print(f"gpu_check: train {s['epochs_completed']} epochs on {s['train_images']} images in "
      f"{wall:.1f} s wall, {s['train_images_per_s']:.1f} train images/s, peak GPU memory "
      f"{peak:.0f} MiB, mixed precision {'on' if amp else 'off'}")
EOF
}
TRAIN_ARGS=("$WORK/out/splits" --model "$MODEL" "${WEIGHTS_ARGS[@]}" "${FREEZE[@]}"
            --image-size "$IMAGE_SIZE"
            --batch-size "$BATCH" --device "$DEVICE" --seed 0 --amp)
train_run "$WORK/runs/p1" "${TRAIN_ARGS[@]}" --epochs 2

"$PY" - "$WORK/runs/p1" <<'EOF'
import math, sys
import pyarrow.parquet as pq
m = pq.read_table(f"{sys.argv[1]}/metrics.parquet").to_pylist()
losses = [(r["epoch"], k, r[k]) for r in m for k in ("train_loss", "val_loss")
          if r.get(k) is not None]
bad = [x for x in losses if not math.isfinite(x[2])]
assert losses and not bad, f"non-finite losses: {bad or 'none recorded'}"
print(f"gpu_check: {len(losses)} losses recorded, all finite "
      f"(last train_loss {[x for x in losses if x[1] == 'train_loss'][-1][2]:.4f})")
EOF

t=$SECONDS
bddoia features --checkpoint "$WORK/runs/p1/best.pt" "$WORK/out/splits" \
  --cache-dir "$WORK/fc_fresh" --device "$DEVICE"
WALL=$(elapsed $t)
"$PY" - "$WORK/out/splits" "$WALL" <<'EOF'
import sys
import pyarrow.parquet as pq
n = sum(pq.read_metadata(f"{sys.argv[1]}/{s}.parquet").num_rows for s in ("train", "val", "test"))
w = max(1, int(sys.argv[2]))
print(f"gpu_check: features of {n} images into a fresh cache in {w} s: {n / w:.1f} images/s "
      "(process start and model load included)")
EOF

t=$SECONDS
bddoia audit --checkpoint "$WORK/runs/p1/best.pt" "$WORK/out/splits" --out "$WORK/audit" \
  --device "$DEVICE" --force
say "audit on $DEVICE in $(elapsed $t) s"

t=$SECONDS
cat > "$WORK/pg_probe.py" <<'EOF'
import os, torch, torch.distributed as dist
cuda = os.environ["GC_DEVICE"].startswith("cuda")
dist.init_process_group("nccl" if cuda else "gloo")
x = torch.ones(4, device="cuda" if cuda else "cpu") * (dist.get_rank() + 1)
dist.all_reduce(x)
assert float(x.sum()) == 4 * sum(range(1, dist.get_world_size() + 1)), x
print(f"gpu_check: {dist.get_backend()} all_reduce over {dist.get_world_size()} process(es) ok")
dist.destroy_process_group()
EOF
GC_DEVICE="$DEVICE" "$PY" -m torch.distributed.run --standalone --nproc_per_node 1 \
  "$WORK/pg_probe.py"
"$PY" -m torch.distributed.run --standalone --nproc_per_node 1 -m bddoia_tools -q train \
  "${TRAIN_ARGS[@]}" --epochs 1 --out "$WORK/runs/ddp" --force
test -f "$WORK/runs/ddp/best.pt"
say "torchrun --nproc_per_node 1: process group and one training epoch in $(elapsed $t) s"

t=$SECONDS
bddoia evaluate --checkpoint "$WORK/runs/p1/best.pt" "$WORK/out/splits" --split test \
  --out "$WORK/eval_cpu" --device cpu --force
bddoia audit --checkpoint "$WORK/runs/p1/best.pt" "$WORK/out/splits" --out "$WORK/audit_cpu" \
  --splits val,test --no-augment --device cpu --force  # the augmentation search ran on $DEVICE
"$PY" - "$WORK/audit_cpu" <<'EOF'
import sys
import duckdb
con = duckdb.connect(f"{sys.argv[1]}/audit.duckdb", read_only=True)
n, bad = con.execute("SELECT count(*), count(*) FILTER (WHERE NOT isfinite(u)) "
                     "FROM label_scores").fetchone()
assert n > 0 and bad == 0, (n, bad)
print(f"gpu_check: the checkpoint evaluates and audits on the CPU ({n} label rows, u finite)")
EOF
say "CPU portability in $(elapsed $t) s"
say "all checks passed in $(elapsed $T_START) s"
