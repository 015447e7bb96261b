"""Embree's rays/s on the height fields of `cargo bench -p farm-core --bench throughput`.

Same triangles, same rays (coherent pinhole grid, incoherent uniform
directions from the same hash), 1M-ray batches through embreex (Embree 4,
single-ray kernels called in a loop on one thread), closest hit
(INTERSECT) and shadow (OCCLUDED). Run it right after our bench, or
alternate the two, and compare per-thread figures.

    python3 -m pip install embreex numpy
    python3 bench/embree-rays.py [--sizes 22,224,708,1581] [--rays 1000000] [--repeat 3]
"""
import argparse, statistics, time

import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

M64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def hash01(i):
    """The bench's splitmix-style hash of u64 indices to [0, 1) f32."""
    with np.errstate(over="ignore"):
        z = i.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return ((z >> np.uint64(40)).astype(np.float32) / np.float32(1 << 24)).astype(np.float32)


def height_field(n):
    j, i = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    x = (i.astype(np.float32) / np.float32(n) * 2 - 1).ravel()
    z = (j.astype(np.float32) / np.float32(n) * 2 - 1).ravel()
    y = 0.1 * np.sin(7 * x) * np.cos(5 * z) + 0.03 * np.sin(31 * x + 17 * z)
    verts = np.stack([x, y.astype(np.float32), z], axis=1).astype(np.float32)
    jj, ii = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (jj * (n + 1) + ii).ravel()
    b, c, d = a + 1, a + n + 1, a + n + 2
    tris = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]).astype(np.int32)
    return verts, tris


def rays(kind, count):
    idx = np.arange(count, dtype=np.uint64)
    if kind == "coherent":
        side = int(np.sqrt(count))
        u = (idx % np.uint64(side)).astype(np.float32) / np.float32(side)
        v = (idx // np.uint64(side)).astype(np.float32) / np.float32(side)
        org = np.tile(np.array([0.0, 2.0, 2.0], np.float32), (count, 1))
        d = np.stack([u * 1.6 - 0.8, -np.ones(count, np.float32), v * 1.6 - 1.8], 1)
    else:
        zc = 1 - 2 * hash01(4 * idx)
        phi = 2 * np.float32(np.pi) * hash01(4 * idx + np.uint64(1))
        r = np.sqrt(np.maximum(1 - zc * zc, 0))
        org = np.stack([hash01(4 * idx + np.uint64(2)) * 2 - 1, np.full(count, 0.15, np.float32),
                        hash01(4 * idx + np.uint64(3)) * 2 - 1], 1)
        d = np.stack([r * np.cos(phi), zc, r * np.sin(phi)], 1)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return np.ascontiguousarray(org, np.float32), np.ascontiguousarray(d, np.float32)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", default="22,224,708,1581")
    ap.add_argument("--rays", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    for n in (int(s) for s in a.sizes.split(",")):
        verts, tris = height_field(n)
        scene = rtcs.EmbreeScene()
        t0 = time.perf_counter()
        TriangleMesh(scene, verts, tris)
        o1, d1 = rays("coherent", 16)
        scene.run(o1, d1)  # the first query commits (builds) the scene
        build = time.perf_counter() - t0
        print(f"height field: {len(tris)} triangles, embree scene + BVH build {build:.3f} s")
        for kind in ("coherent", "incoherent"):
            org, d = rays(kind, a.rays)
            for query, label in (("INTERSECT", "closest hit"), ("OCCLUDED", "shadow")):
                times, hits = [], 0
                for _ in range(a.repeat):
                    t0 = time.perf_counter()
                    res = scene.run(org, d, query=query)
                    times.append(time.perf_counter() - t0)
                    hits = int(np.count_nonzero(np.asarray(res) != -1))
                rate = a.rays / statistics.median(times) / 1e6
                print(f"  {label:11}, {kind:10}: {rate:.2f} M rays/s on 1 thread ({100 * hits / a.rays:.0f} % hit)")


if __name__ == "__main__":
    main()
