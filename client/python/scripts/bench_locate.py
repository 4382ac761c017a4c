#!/usr/bin/env python3
"""What `Locus.locate()` costs from Python on top of the server: round trips
of a full 640×480 cloud that the server decodes and validates and then
answers NOT_FOUND (no model for the type), so no search runs. The Rust twin is
`cargo bench -p locus-tests --bench locate_rtt -- CALLS URL`; run both against
the same server and compare the p50s.

    python client/python/scripts/bench_locate.py [--calls 200] [--server 127.0.0.1:50051]

Two inputs: a numpy (480, 640, 3) float32 array (packed to point_step 12 in
the call, 3.7 MB), and a `locus.v1.PointCloud` of 16-byte points built once
(4.9 MB, the Rust bench's request).
"""

from __future__ import annotations

import argparse
import contextlib
import time

import numpy as np

import locus
from locus.cloud import PointsLike
from locus.v1 import types_pb2


def run(cell: locus.Locus, points: PointsLike, calls: int) -> list[float]:
    out = []
    for _ in range(calls):
        start = time.perf_counter()
        with contextlib.suppress(locus.NotFound):
            cell.locate("no-such-part", points, np.eye(4))
        out.append((time.perf_counter() - start) * 1e3)
    return out


def summary(ms: list[float]) -> str:
    a = np.asarray(ms)
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return f"p50 {p50:.2f} ms, p90 {p90:.2f} ms, p99 {p99:.2f} ms, min {a.min():.2f} ms, max {a.max():.2f} ms"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--server", default="127.0.0.1:50051")
    args = parser.parse_args()
    hw3 = np.zeros((480, 640, 3), dtype=np.float32)
    hw3[..., 2] = 1.0
    point16 = np.array([0.0, 0.0, 1.0, 0.0], dtype="<f4").tobytes()
    raw = types_pb2.PointCloud(data=point16 * (640 * 480), point_step=16, width=640, height=480, frame_id="camera")
    with locus.Locus(args.server, timeout=30) as cell:
        try:
            cell.locate("no-such-part", hw3, np.eye(4))
            raise SystemExit("expected NOT_FOUND")
        except locus.NotFound:
            pass
        for name, points in (("numpy (480, 640, 3) float32, 3.7 MB", hw3), ("PointCloud point_step 16, 4.9 MB", raw)):
            run(cell, points, 10)  # warm up
            print(f"locate() from Python, {name}: {summary(run(cell, points, args.calls))}")


if __name__ == "__main__":
    main()
