#!/bin/bash
# the lopr-all candidate of lowest val IS_5->30 after its --schedule calibration, then test + unseen-seed test
set -e
while pgrep -f "after-cb.sh" >/dev/null; do sleep 10; done
R=/work/runs/lopr-cpu
cd /work/runs/src-cb && export PYTHONPATH=/work/runs/src-cb
python - <<'PY'
import shutil
from pathlib import Path
from ogmbench.forecaster import load_checkpoint
from lopr.calibrate import _setting
R = Path("/work/runs/lopr-cpu")
cands = {"cpu-mc-bom (shipped)": R / "calibrated-sched/lopr-all.safetensors",
         "cpu-mc-dec": R / "calibrated-dec/lopr-all.safetensors",
         "cpu-mc-dec-cb": R / "calibrated-dec-cb/lopr-all.safetensors",
         "z-noise control": R / "calibrated-sched-control/lopr-all.safetensors"}
rows = {}
for name, path in cands.items():
    cal = load_checkpoint(path).extra["calibration"]
    chosen = cal["chosen"]
    row = next(r for r in cal["sweep"] if _setting(r) == chosen)
    rows[name] = row
    print(f"{name:24s} {chosen} val IS_5->15 {row['IS_5->15']:.3f} IS_5->30 {row['IS_5->30']:.3f} Acc {row['Acc']:.3f}")
best = min(rows, key=lambda n: rows[n]["IS_5->30"])
print("lowest val IS_5->30:", best)
out = R / "chosen-final"; out.mkdir(exist_ok=True)
shutil.copy(cands[best], out / "lopr-all.safetensors")
(out / "picked.txt").write_text(best + "\n")
PY
for ST in bench unseen; do
  echo "eval $ST start $(date -u +%T) load $(cut -d' ' -f1-3 /proc/loadavg)"
  python -m ogmbench.bench.leaderboard_run --store /work/bench/$ST.zarr --out /work/runs/eval/$ST-test-final \
      --stride 5 --checkpoints $R/chosen-final --model lopr-all --no-progress
  echo "eval $ST end $(date -u +%T) load $(cut -d' ' -f1-3 /proc/loadavg)"
done
echo done
