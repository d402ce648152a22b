#!/usr/bin/env python3
"""Writes demo_scene.ply: a synthetic tabletop (box, cylinder, sphere on a table) seen by a
Kinect-like camera 0.62 m away, ray-cast analytically at 320x180 and stored as a binary PLY of
camera-frame points (OpenCV axes: x right, y down, z forward), metres. Pure Python, deterministic.

    python3 models/demo/make_scene.py models/demo/demo_scene.ply
"""
import math
import struct
import sys

W, H = 320, 180
FX, FY, CX, CY = 631.55 / 4, 631.21 / 4, 638.44 / 4, 366.50 / 4

# Camera in the table frame (z up): looking at the table centre from above and in front.
EYE = (0.0, -0.42, 0.46)
TARGET = (0.0, 0.0, 0.03)


def sub(a, b): return (a[0] - b[0], a[1] - b[1], a[2] - b[2])
def dot(a, b): return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
def cross(a, b): return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])
def norm(a):
    n = math.sqrt(dot(a, a))
    return (a[0] / n, a[1] / n, a[2] / n)


fwd = norm(sub(TARGET, EYE))          # camera z
right = norm(cross(fwd, (0, 0, 1)))   # camera x
down = cross(fwd, right)              # camera y


def hit_table(o, d):
    if abs(d[2]) < 1e-9:
        return None
    t = -o[2] / d[2]
    p = (o[0] + t * d[0], o[1] + t * d[1])
    return t if t > 0 and abs(p[0]) < 0.3 and abs(p[1]) < 0.3 else None


def hit_box(o, d, lo, hi):
    t0, t1 = -1e9, 1e9
    for k in range(3):
        if abs(d[k]) < 1e-12:
            if o[k] < lo[k] or o[k] > hi[k]:
                return None
            continue
        a, b = (lo[k] - o[k]) / d[k], (hi[k] - o[k]) / d[k]
        t0, t1 = max(t0, min(a, b)), min(t1, max(a, b))
    return t0 if t1 >= t0 > 0 else None


def hit_cylinder(o, d, c, r, h):
    ox, oy = o[0] - c[0], o[1] - c[1]
    a = d[0] ** 2 + d[1] ** 2
    b = 2 * (ox * d[0] + oy * d[1])
    q = ox * ox + oy * oy - r * r
    best = None
    disc = b * b - 4 * a * q
    if a > 1e-12 and disc >= 0:
        t = (-b - math.sqrt(disc)) / (2 * a)
        z = o[2] + t * d[2]
        if t > 0 and 0 <= z <= h:
            best = t
    if abs(d[2]) > 1e-12:  # top cap
        t = (h - o[2]) / d[2]
        x, y = o[0] + t * d[0] - c[0], o[1] + t * d[1] - c[1]
        if t > 0 and x * x + y * y <= r * r and (best is None or t < best):
            best = t
    return best


def hit_sphere(o, d, c, r):
    oc = sub(o, c)
    b = dot(oc, d)
    disc = b * b - (dot(oc, oc) - r * r)
    if disc < 0:
        return None
    t = -b - math.sqrt(disc)
    return t if t > 0 else None


def main(path):
    pts = []
    for v in range(H):
        for u in range(W):
            x, y = (u - CX) / FX, (v - CY) / FY
            d = norm(tuple(right[k] * x + down[k] * y + fwd[k] for k in range(3)))
            ts = [hit_table(EYE, d),
                  hit_box(EYE, d, (-0.03, -0.02, 0.0), (0.03, 0.02, 0.10)),
                  hit_cylinder(EYE, d, (0.11, 0.04), 0.03, 0.08),
                  hit_sphere(EYE, d, (-0.11, 0.05, 0.035), 0.035)]
            ts = [t for t in ts if t is not None]
            if not ts:
                continue
            t = min(ts)
            # Camera-frame coordinates: z along the optical axis.
            p = tuple(d[k] * t for k in range(3))
            pts.append((dot(p, right), dot(p, down), dot(p, fwd)))
    with open(path, "wb") as f:
        f.write(b"ply\nformat binary_little_endian 1.0\n")
        f.write(b"comment econgrasp synthetic demo scene (models/demo/make_scene.py)\n")
        f.write(f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n".encode())
        for p in pts:
            f.write(struct.pack("<3f", *p))
    print(f"wrote {path}: {len(pts)} points")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "demo_scene.ply")
