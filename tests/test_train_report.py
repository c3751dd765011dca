"""ogmbench.models.train_report: merged Lightning logs, curves and the summary JSON."""
import csv
import json

from ogmbench.models.train_report import read_lightning_logs, write_train_report


def _write_log(run_dir, version, rows):
    d = run_dir / "logs" / f"version_{version}"
    d.mkdir(parents=True)
    keys = ["epoch", "step", "train/loss", "val/IS"]
    with (d / "metrics.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in keys})


def test_resumed_attempts_merge_and_the_later_attempt_wins(tmp_path):
    _write_log(tmp_path, 0, [{"step": 9, "train/loss": 1.0}, {"step": 19, "train/loss": 0.8},
                             {"step": 19, "val/IS": 40.0}])
    # resumed from the step-10 checkpoint: step 19 is logged again, then training goes on
    _write_log(tmp_path, 1, [{"step": 19, "train/loss": 0.7}, {"step": 29, "train/loss": 0.5}])
    rows = read_lightning_logs(tmp_path)
    assert list(rows) == [9, 19, 29]
    assert rows[19] == {"train/loss": 0.7, "val/IS": 40.0}
    path = write_train_report(tmp_path, {"model": "x", "steps": 30, "wall_s": 1.5})
    summary = json.loads(path.read_text())
    assert summary["steps"] == 30 and summary["logged_steps"] == 3
    assert summary["logged_metrics"] == ["train/loss", "val/IS"]
    assert summary["machine"]["cpu_count"] >= 1
    lines = (tmp_path / "loss_curves.csv").read_text().splitlines()
    assert lines[0] == "step,train/loss,val/IS" and lines[3] == "29,0.5,"
    assert (tmp_path / "loss_curves.png").stat().st_size > 1000


def test_cpu_model_is_the_cpuinfo_model_name_and_falls_back_to_platform(monkeypatch, tmp_path):
    import builtins
    import platform

    from ogmbench import machine

    real_open = builtins.open
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: X\nmodel name\t: Test CPU 9000 @ 1GHz\n")
    monkeypatch.setattr(builtins, "open",
                        lambda p, *a, **k: real_open(info if p == "/proc/cpuinfo" else p, *a, **k))
    assert machine.cpu_model() == "Test CPU 9000 @ 1GHz"

    def missing(p, *a, **k):
        if p == "/proc/cpuinfo":
            raise FileNotFoundError(p)
        return real_open(p, *a, **k)
    monkeypatch.setattr(builtins, "open", missing)
    assert machine.cpu_model() == (platform.processor() or platform.machine())
