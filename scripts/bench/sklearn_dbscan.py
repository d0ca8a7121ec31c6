#!/usr/bin/env python3
"""The scikit-learn anchor for pvfleet's DBSCAN benchmark.

Reads DIR/points.f64 (lat, lon degrees as little-endian f64 pairs, written by the Rust
bench), runs DBSCAN(eps=eps_m/6371008.8, min_samples, metric='haversine',
algorithm='ball_tree') on one thread, and prints one JSON line: wall time of fit(), peak RSS
growth during the fit, and whether its partition equals pvfleet's (DIR/labels.u32, noise
counted as singletons).
"""
import json
import resource
import sys
import time

import numpy as np
from sklearn.cluster import DBSCAN

R = 6371008.8


def rss_kib():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def same_partition(a, b):
    pairs = np.unique(np.stack([a, b], axis=1), axis=0)
    return len(pairs) == len(np.unique(a)) == len(np.unique(b))


def main():
    d, eps_m, min_samples = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
    pts = np.fromfile(f"{d}/points.f64", dtype="<f8").reshape(-1, 2)
    X = np.radians(pts)
    before = rss_kib()
    t = time.perf_counter()
    labels = DBSCAN(eps=eps_m / R, min_samples=min_samples, metric="haversine",
                    algorithm="ball_tree", n_jobs=1).fit(X).labels_
    secs = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB, process lifetime
    noise = labels < 0
    part = labels.astype(np.int64).copy()
    part[noise] = labels.max() + 1 + np.arange(noise.sum())
    ours = np.fromfile(f"{d}/labels.u32", dtype="<u4").astype(np.int64)
    print(json.dumps({
        "what": "sklearn_dbscan", "n": len(pts), "seconds": round(secs, 4),
        "peak_rss_growth_bytes": max(0, peak - before) * 1024,
        "clusters": int(len(np.unique(part))), "same_partition_as_pvfleet": bool(same_partition(part, ours)),
    }))


if __name__ == "__main__":
    main()
