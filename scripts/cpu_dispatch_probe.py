"""Which CPU-dependent code paths change the simulator's (or build-grids') output?

Runs one small job (a simulated nuScenes or Waymo scene, the traffic model, or build-grids on a
simulated scene) in a fresh subprocess per *variant* and compares its decoded content
(``ogmbench.data.sim.content``) with the host run's:

- ``host``: the machine as it is;
- ``npy-baseline``: ``NPY_DISABLE_CPU_FEATURES`` = every dispatched feature this CPU has, so numpy
  runs its baseline (SSE3) loops;
- ``numba-generic``: ``NUMBA_CPU_NAME=generic`` (no FMA, no AVX in numba's code);
- ``cv2-unoptimised``: ``cv2.setUseOptimized(False)``;
- ``openblas-<core>``: ``OPENBLAS_CORETYPE`` set to another kernel family;
- ``torch-default``: ``ATEN_CPU_CAPABILITY=default`` (torch's kernels without AVX2/AVX-512);
- ``onednn-sse41``: ``ONEDNN_MAX_CPU_ISA=SSE41`` (oneDNN's convolutions without AVX);
- ``ulp-<ufunc>``: that numpy ufunc's float results nudged by one ulp (``np.nextafter``). A CPU
  with other SIMD kernels (AVX-512's SVML loops in numpy) gives results that differ from this
  machine's in the last bit, so a job whose output changes here is not bit-stable across CPUs
  even where this CPU cannot run the other kernels;
- ``restricted``: all of these at once (``RESTRICTED``; what tests/test_sim_reference.py runs).
  Parts of a variant are joined with ``+``.

    python scripts/cpu_dispatch_probe.py --job sim-nuscenes [--variants host,npy-baseline,...]

Prints one line per variant: identical, or the differing streams and arrays.

    python scripts/cpu_dispatch_probe.py --write-reference tests/data/sim_reference.json

writes the host's content of the jobs tests/test_sim_reference.py pins (``REFERENCE_JOBS``), for a
deliberate change of what the simulator writes (say why in the commit message).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

ULP_UFUNCS = ("sin", "cos", "tan", "arcsin", "arccos", "arctan", "arctan2", "sinh", "cosh", "tanh",
              "exp", "exp2", "expm1", "log", "log2", "log10", "log1p", "cbrt", "power", "hypot")
OPENBLAS_CORES = ("Sandybridge", "Nehalem", "Prescott")
JOBS = ("sim-nuscenes", "sim-waymo", "traffic", "build", "evaluate")
EVALUATED = ("last-frame", "cv-warp", "simvp", "lopr-det")  # the evaluate job's models
REFERENCE_JOBS = ("sim-nuscenes", "sim-waymo", "traffic")


def dispatched_features() -> list[str]:
    from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]


RESTRICTED = "npy-baseline+numba-generic+cv2-unoptimised+openblas-Prescott+ulp-all"


def variant_env(variant: str, numba_cache: str | None = None) -> dict:
    """The environment of a child run of ``variant`` (parts joined by ``+``)."""
    env = dict(os.environ)
    for part in variant.split("+"):
        if part == "npy-baseline":
            env["NPY_DISABLE_CPU_FEATURES"] = " ".join(dispatched_features())
        elif part == "numba-generic":
            env["NUMBA_CPU_NAME"] = "generic"
            env["NUMBA_CACHE_DIR"] = numba_cache or tempfile.mkdtemp(prefix="numba-generic-")
        elif part.startswith("openblas-"):
            env["OPENBLAS_CORETYPE"] = part.split("-", 1)[1]
        elif part == "torch-default":
            env["ATEN_CPU_CAPABILITY"] = "default"
        elif part == "onednn-sse41":
            env["ONEDNN_MAX_CPU_ISA"] = "SSE41"
    return env


class _Nudged:
    """A numpy ufunc whose float results are one ulp up (attributes such as ``nin`` forwarded)."""

    def __init__(self, ufunc):
        self._ufunc = ufunc

    def __getattr__(self, name):
        return getattr(self._ufunc, name)

    def __call__(self, *args, **kw):
        import numpy as np

        r = self._ufunc(*args, **kw)
        if isinstance(r, np.ndarray) and r.dtype.kind == "f":
            return np.nextafter(r, np.inf).astype(r.dtype, copy=False)
        if isinstance(r, (float, np.floating)):
            return type(r)(np.nextafter(r, np.inf))
        return r


def _nudge_ufuncs(names, jobs=()) -> None:
    """Replace numpy's ufuncs ``names`` by ``_Nudged`` wrappers, after the libraries that index
    ufuncs at import time are loaded. Only code that calls them through ``np.<name>`` from Python
    sees it; numba kernels call libm."""
    import numpy as np

    import ogmbench.data.sim.run, ogmbench.data.sim.scene  # noqa: F401,E401 (import first)
    if any(j in ("build", "evaluate") for j in jobs):
        import ogmbench.data.build  # noqa: F401
    for name in names:
        setattr(np, name, _Nudged(getattr(np, name)))


def run_job(job: str, out: str) -> dict:
    """The job itself (in the child): returns its content as JSON."""
    from ogmbench.data.sim.content import content_to_json, dataset_content, traffic_content

    if job == "traffic":
        from ogmbench.data.sim.scene import make_scene

        return content_to_json(traffic_content(make_scene(12, 0, 20.0).traj))
    from ogmbench.data.sim.run import SimConfig, simulate

    fmt = "waymo" if job == "sim-waymo" else "nuscenes"
    root = os.path.join(out, f"sim-{job}")
    seconds = 6.0 if job == "evaluate" else 2.0  # 61 frames: a few 5 + 30 frame windows
    simulate(SimConfig(out=root, format=fmt, scenes=1, seconds=seconds, seed=3, workers=1,
                       camera_width=160, camera_height=90, all_cameras=(fmt == "nuscenes")),
             progress=False)
    if job in ("sim-nuscenes", "sim-waymo"):
        return content_to_json(dataset_content(root))
    import numpy as np

    from ogmbench.data.build import BuildConfig

    from ogmbench.data.build_store import build_store
    from ogmbench.data.sim.content import Collector
    from ogmbench.data.sources.nuscenes import NuScenesSource
    from ogmbench.data.store import OgmStore

    path = os.path.join(out, f"{job}.zarr")
    build_store(NuScenesSource(root, "v1.0-mini"), path, BuildConfig(), workers=1, progress=False)
    store = OgmStore.open(path)
    col = Collector()
    if job == "evaluate":
        from ogmbench.evaluation.evaluate import EvalConfig, evaluate_model

        split = store.scene(store.scene_names()[0]).split
        for model in EVALUATED:
            res = os.path.join(out, f"{model}.json")
            evaluate_model(model, path, EvalConfig(split=split, stride=5, samples=2, bootstrap_resamples=200),
                           out=res, progress=False)
            with open(res) as f:
                leaves = {}
                _numeric_leaves(json.load(f).get("metrics", {}), "", leaves)
            col.add(f"evaluate/{model}", "results", {k: np.asarray(v, np.float64) for k, v in leaves.items()})
        return content_to_json(col.result())
    for name in store.scene_names():
        g = store.scene(name).group
        for key in sorted(g.array_keys()):
            a = np.asarray(g[key][:])
            for k in range(a.shape[0] if a.ndim else 1):
                col.add(f"store/{name}/{key}", str(k), {key: a[k] if a.ndim else a})
    return content_to_json(col.result())


def _numeric_leaves(obj, prefix: str, out: dict) -> None:
    """The numbers of a results JSON's metrics, by dotted path (lists of numbers kept whole)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            _numeric_leaves(v, f"{prefix}{k}.", out)
    elif isinstance(obj, list) and obj and all(isinstance(v, (int, float)) or v is None for v in obj):
        out[prefix[:-1]] = [float("nan") if v is None else v for v in obj]
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _numeric_leaves(v, f"{prefix}{i}.", out)
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
        out[prefix[:-1]] = [obj]


def child(args) -> int:
    jobs = args.job.split(",")
    for part in args.child.split("+"):
        if part.startswith("ulp-"):
            _nudge_ufuncs(ULP_UFUNCS if part == "ulp-all" else [part[4:]], jobs)
        elif part == "cv2-unoptimised":
            import cv2

            cv2.setUseOptimized(False)
    with tempfile.TemporaryDirectory() as tmp:  # several jobs (a,b): {job: content}
        content = {job: run_job(job, tmp) for job in jobs} if len(jobs) > 1 else run_job(jobs[0], tmp)
    with open(args.result, "w") as f:
        json.dump(content, f)
    return 0


def start_variant(job: str, variant: str, result: str, numba_cache: str | None = None) -> subprocess.Popen:
    """Start ``job`` under ``variant`` in a fresh interpreter; its content JSON goes to
    ``result``. :return: the running process (stdout and stderr piped, text)."""
    return subprocess.Popen([sys.executable, os.path.abspath(__file__), "--job", job, "--child", variant,
                             "--result", result], env=variant_env(variant, numba_cache),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def run_variant(job: str, variant: str, result: str, numba_cache: str | None = None):
    """:func:`start_variant` and wait. :return: (returncode, stderr)."""
    proc = start_variant(job, variant, result, numba_cache)
    _, err = proc.communicate()
    return proc.returncode, err


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--job", default="sim-nuscenes",
                   help=f"one of {', '.join(JOBS)} (the child also takes several, comma-separated)")
    p.add_argument("--variants", default=None,
                   help="comma-separated (default: host, npy-baseline, numba-generic, "
                        "cv2-unoptimised, openblas-*, ulp-* for every transcendental ufunc)")
    p.add_argument("--write-reference", metavar="JSON", help="write the golden content of REFERENCE_JOBS")
    p.add_argument("--child", help=argparse.SUPPRESS)
    p.add_argument("--result", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return child(args)
    if args.job not in JOBS:
        p.error(f"--job must be one of {', '.join(JOBS)}")
    if args.write_reference:
        import cv2
        import numpy as np

        out = {"made_with": {"numpy": np.__version__, "cv2": cv2.__version__}}
        with tempfile.TemporaryDirectory() as tmp:
            for job in REFERENCE_JOBS:
                out[job] = run_job(job, tmp)
        with open(args.write_reference, "w") as f:
            json.dump(out, f, separators=(",", ":"))
        print(f"wrote {args.write_reference}")
        return 0
    from ogmbench.data.sim.content import compare_content, content_from_json

    variants = (args.variants.split(",") if args.variants else
                ["host", "npy-baseline", "numba-generic", "cv2-unoptimised"]
                + [f"openblas-{c}" for c in OPENBLAS_CORES] + [f"ulp-{u}" for u in ULP_UFUNCS] + [RESTRICTED])
    if variants[0] != "host":
        variants.insert(0, "host")
    results = {}
    status = 0
    with tempfile.TemporaryDirectory() as tmp:
        for v in variants:
            res = os.path.join(tmp, f"{v}.json")
            code, err = run_variant(args.job, v, res)
            if code:
                print(f"{v}: failed ({err.strip().splitlines()[-1] if err.strip() else code})")
                status = 1
                continue
            with open(res) as f:
                results[v] = content_from_json(json.load(f))
            if v == "host":
                print(f"host: {sum(len(a['_frames']) for a in results[v].values())} frames in "
                      f"{len(results[v])} streams", flush=True)
                continue
            diff = compare_content(results["host"], results[v])
            print(f"{v}: {'identical' if not diff else f'{len(diff)} differing array(s)'}", flush=True)
            for line in diff[:12]:
                print(f"    {line}")
            status |= bool(diff)
    return status


if __name__ == "__main__":
    sys.exit(main())
