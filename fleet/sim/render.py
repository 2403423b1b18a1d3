"""Procedural renderer of the simulated door world: one frame from an ``Environment`` and a seed.

How a frame is made (all OpenCV + numpy, 320x240, ~15 ms):
1. Layout: a box room or a long corridor; a pinhole camera at robot height (0.5-1.2 m) with a
   random yaw, tilt and roll. World axes: x right, y up, z forward, floor at y = 0.
2. Every flat thing (walls, floor, ceiling, door frames, leaves, distractor faces) is a 3D
   rectangle with a small texture canvas; ``cv2.warpPerspective`` maps the canvas through the
   exact plane-to-image homography ``K R [U V O-C]`` and a near-plane-clipped polygon masks
   it. Things are drawn far to near (painter's order).
3. Doors sit in wall slots: a frame, then either a closed leaf or (open) a view into a lit room
   behind the wall with the leaf swung 20-110 degrees into it. An id map records which door
   owns each pixel; later drawing (distractors in front, occluders) overwrites it, so the
   ground-truth box is the *visible* extent of frame + opening, clipped to the image.
4. Light: per-pixel depth from the plane equations gives a falloff, plus vignette, soft shadows,
   tint, exposure and haze; then sensor noise, blur and JPEG.

Ground truth: label 0 closed, 1 open; ``difficult`` when less than 40 % of the door is visible
or the visible box is under 16 px tall (VOC style).
Determinism: every random draw comes from one ``numpy.random.Generator`` seeded with
``(env.seed, seed)``; the texture bank is built from a fixed seed, so the same environment and
seed give identical pixels and boxes in any process.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from fleet.sim.environment import Environment
from perception_common.samples import Sample

__all__ = ["RENDER_VERSION", "W", "H", "NEAR", "DIFFICULT_VISIBLE", "DIFFICULT_HEIGHT", "hsv_to_bgr",
           "surface_texture", "Camera", "Rect3D", "Scene", "Wall", "door_leaf_texture", "frame_rng",
           "render_frame"]

# Bump when the rendered distribution changes: cached sets (fleet.sim.dataset) are keyed on it.
RENDER_VERSION = 1

W, H = 320, 240
NEAR = 0.05
DIFFICULT_VISIBLE = 0.4
DIFFICULT_HEIGHT = 16.0
_PX_PER_M = 32  # texture canvas resolution of walls, floors, furniture (they are low-frequency)
_PX_PER_M_DOOR = 56  # door leaves carry the detail (panels, handle)


# ------------------------------------------------------------------------------ random helpers
class _Draw:
    """Thin wrapper: draws from the environment's distributions with one Generator."""

    def __init__(self, env: Environment, rng: np.random.Generator):
        self.env, self.rng = env, rng

    def u(self, r) -> float:
        return float(self.rng.uniform(r[0], r[1])) if r[1] > r[0] else float(r[0])

    def p(self, prob: float) -> bool:
        return bool(self.rng.random() < prob)

    def pick(self, weights: dict) -> str:
        keys = list(weights)
        cum = np.cumsum([float(weights[k]) for k in keys])
        i = int(np.searchsorted(cum, self.rng.random() * cum[-1], side="right"))
        return keys[min(i, len(keys) - 1)]

    def color(self, boxes: list) -> np.ndarray:
        """BGR float32 [3] in 0..1 from a list of HSV boxes."""
        box = boxes[int(self.rng.integers(len(boxes)))]
        return hsv_to_bgr(self.u(box[0]), self.u(box[1]), self.u(box[2]))


def hsv_to_bgr(h: float, s: float, v: float) -> np.ndarray:
    h = (h % 360.0) / 60.0
    i = int(h) % 6
    f = h - int(h)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    r, g, b = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return np.array([b, g, r], dtype=np.float32)


def _mix(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    return (a * (1 - t) + b * t).astype(np.float32)


# ------------------------------------------------------------------------------ texture bank
_BANK: dict[str, np.ndarray] = {}


def _bank() -> dict[str, np.ndarray]:
    """Fixed-seed noise images shared by all frames (built once per process, ~20 ms)."""
    if not _BANK:
        g = np.random.default_rng(12345)

        def smooth(size, cells):
            small = g.random((cells, cells)).astype(np.float32)
            return cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)

        fine = g.random((256, 256)).astype(np.float32)
        _BANK["fine"] = fine - 0.5
        _BANK["smooth"] = (0.6 * smooth(256, 6) + 0.4 * smooth(256, 24)) - 0.5
        _BANK["blotch"] = smooth(256, 10) - 0.5
        # wood grain: stretched noise along x with wavy lines
        yy = np.arange(256, dtype=np.float32)[:, None]
        warp = smooth(256, 5) * 18
        grain = np.sin((yy + warp) * 0.9) * 0.5 + np.sin((yy + warp * 0.5) * 0.23) * 0.5
        streak = cv2.resize(g.random((256, 16)).astype(np.float32), (256, 256))
        _BANK["wood"] = (0.35 * grain + 0.65 * (streak - 0.5)).astype(np.float32)
        # sensor noise, flat: per-channel plus a shared luminance part (real sensors are
        # correlated across channels); a frame takes a contiguous window at a random offset
        lum = g.standard_normal((2 * H * W, 1), dtype=np.float32)
        _BANK["gauss"] = ((g.standard_normal((2 * H * W, 3), dtype=np.float32) + 0.5 * lum) / np.float32(1.118)).reshape(-1)
    return _BANK


def _noise_crop(kind: str, w: int, h: int, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """A [h, w] float32 crop of the bank (resized), zero mean-ish."""
    src = _bank()[kind]
    cw = int(max(8, min(256, 256 / scale)))
    x0 = int(rng.integers(0, 256 - cw + 1))
    y0 = int(rng.integers(0, 256 - cw + 1))
    crop = src[y0:y0 + cw, x0:x0 + cw]
    if kind != "wood" and rng.random() < 0.5:  # wood keeps its grain direction (horizontal lines)
        crop = crop.T
    return cv2.resize(crop, (w, h), interpolation=cv2.INTER_LINEAR)


def _canvas(w_m: float, h_m: float, cap: int = 384, ppm: int = _PX_PER_M) -> tuple[int, int]:
    cw = int(np.clip(w_m * ppm, 4, cap))
    ch = int(np.clip(h_m * ppm, 4, cap))
    return cw, ch


def _to_u8(img: np.ndarray) -> np.ndarray:
    """float 0..1 -> uint8, saturating (cv2 does scale + clip + cast in one pass)."""
    return cv2.convertScaleAbs(np.asarray(img, np.float32), alpha=255.0)


def surface_texture(kind: str, color: np.ndarray, w_m: float, h_m: float, rng: np.random.Generator) -> np.ndarray:
    """Canvas uint8 [ch, cw, 3] of a wall / floor / ceiling texture of ``w_m`` x ``h_m`` metres.
    Every texture is the colour times a brightness map (one float pass, then a saturating cast)."""
    cw, ch = _canvas(w_m, h_m)
    if kind in ("plain", "stucco", "concrete", "carpet"):
        amp = {"plain": 0.04, "stucco": 0.12, "concrete": 0.22, "carpet": 0.18}[kind]
        n = _noise_crop("blotch" if kind == "concrete" else "smooth", cw, ch, rng, 1.0 + 2 * rng.random())
        if kind in ("stucco", "carpet"):
            n += 0.6 * _noise_crop("fine", cw, ch, rng, 4.0 if kind == "carpet" else 1.5)
        m = 1.0 + amp * n
    elif kind == "stripes":
        period = max(3, int(cw / max(1.0, w_m) * rng.uniform(0.08, 0.3)))
        m = 1.0 + 0.04 * _noise_crop("smooth", cw, ch, rng)
        m[:, (np.arange(cw) // period) % 2 == 1] *= rng.uniform(0.8, 0.93)
    elif kind == "wood":
        # vertical grain and plank joints: wall panelling, floor boards running away from the camera
        n = _noise_crop("wood", ch, cw, rng, rng.uniform(0.7, 1.5)).T.copy()
        m = 1.0 + 0.25 * n
        plank = max(3, int(_PX_PER_M * rng.uniform(0.1, 0.25)))
        m[:, ::plank] *= 0.78
    else:  # tiles
        m = 1.0 + 0.06 * _noise_crop("smooth", cw, ch, rng)
        tile = max(4, int(_PX_PER_M * rng.uniform(0.3, 0.6)))
        grout = rng.uniform(0.6, 0.85) if rng.random() < 0.7 else 1.3 + 0.1 / max(float(color.max()), 0.1)
        m[::tile] = grout
        m[:, ::tile] = grout
    return _tint(m, color)


def _tint(m: np.ndarray, color: np.ndarray) -> np.ndarray:
    """Brightness map [h, w] float x BGR colour 0..1 -> uint8 [h, w, 3] (saturating; one
    cv2 pass per channel is ~5x faster than a numpy broadcast)."""
    m = m.astype(np.float32, copy=False)
    return cv2.merge([cv2.convertScaleAbs(m, alpha=255.0 * float(c)) for c in color])


# ------------------------------------------------------------------------------ camera
class Camera:
    """Pinhole camera: world point P -> camera R (P - C) -> pixels K."""

    def __init__(self, pos, yaw_deg, tilt_deg, roll_deg, fov_deg):
        y, t, r = (math.radians(a) for a in (yaw_deg, tilt_deg, roll_deg))
        fwd = np.array([math.sin(y), 0.0, math.cos(y)])
        right = np.array([math.cos(y), 0.0, -math.sin(y)])
        up = np.array([0.0, 1.0, 0.0])
        fwd, up = fwd * math.cos(t) + up * math.sin(t), up * math.cos(t) - fwd * math.sin(t)
        right, up = right * math.cos(r) + up * math.sin(r), up * math.cos(r) - right * math.sin(r)
        self.R = np.stack([right, -up, fwd])  # rows: camera x (right), y (down), z (forward)
        self.C = np.asarray(pos, dtype=np.float64)
        self.f = (W / 2) / math.tan(math.radians(fov_deg) / 2)
        self.K = np.array([[self.f, 0, W / 2], [0, self.f, H / 2], [0, 0, 1.0]])

    def to_cam(self, pts: np.ndarray) -> np.ndarray:
        return (np.asarray(pts, np.float64) - self.C) @ self.R.T

    def project_cam(self, pc: np.ndarray) -> np.ndarray:
        return (self.f * pc[:, :2]) / pc[:, 2:3] + np.array([W / 2, H / 2])


def _clip_near(pc: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (camera coords [n, 3]) against z >= NEAR."""
    if (pc[:, 2] >= NEAR).all():
        return pc
    out = []
    n = len(pc)
    for i in range(n):
        a, b = pc[i], pc[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out).reshape(-1, 3)


class Rect3D:
    """A 3D rectangle: top-left corner O, full-width vector U, full-height vector V (downwards)."""

    def __init__(self, O, U, V):
        self.O, self.U, self.V = (np.asarray(v, np.float64) for v in (O, U, V))

    def corners(self) -> np.ndarray:
        O, U, V = self.O, self.U, self.V
        c = np.empty((4, 3))
        c[0], c[1], c[2], c[3] = O, O + U, O + U + V, O + V
        return c

    def sub(self, a0: float, a1: float, b0: float, b1: float) -> Rect3D:
        """Sub-rectangle in fractions of U (a) and V (b)."""
        return Rect3D(self.O + a0 * self.U + b0 * self.V, (a1 - a0) * self.U, (b1 - b0) * self.V)


# ------------------------------------------------------------------------------ the scene
class Scene:
    """Frame buffers: colour (uint8), light (float32), depth (float32), owner id (uint8)."""

    def __init__(self, cam: Camera, falloff: float, ambient: float):
        self.cam = cam
        self.img = np.zeros((H, W, 3), np.uint8)
        self.light = np.ones((H, W), np.float32)
        self.ids = np.zeros((H, W), np.uint8)
        self.falloff, self.ambient = falloff, ambient
        u = (np.arange(W, dtype=np.float32) - W / 2 + 0.5) / cam.f
        v = (np.arange(H, dtype=np.float32) - H / 2 + 0.5) / cam.f
        self.ru, self.rv = u[None, :], v[:, None]

    def polygon(self, rect: Rect3D):
        """Image polygon (float [n, 2]) of the near-clipped rectangle, or None if behind."""
        pc = _clip_near(self.cam.to_cam(rect.corners()))
        if len(pc) < 3:
            return None
        return self.cam.project_cam(pc)

    def draw(self, rect: Rect3D, canvas: np.ndarray, owner: int = 0, light: float | None = None,
             alpha: float = 1.0, target: np.ndarray | None = None) -> bool:
        """Warp ``canvas`` onto ``rect`` (into ``target`` if given, else the frame, updating the id
        and light maps). ``light`` None: falloff from the plane's depth; else a constant.
        ``alpha`` < 1 blends (glass). Returns whether any pixel was drawn."""
        poly = self.polygon(rect)
        if poly is None:
            return False
        x0, y0 = np.floor(poly.min(0)).astype(int)
        x1, y1 = np.ceil(poly.max(0)).astype(int)
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        if x1 - x0 < 1 or y1 - y0 < 1:
            return False
        bw, bh = x1 - x0, y1 - y0
        ch, cw = canvas.shape[:2]
        R, C = self.cam.R, self.cam.C
        M = np.stack([R @ (rect.U / cw), R @ (rect.V / ch), R @ (rect.O - C)], 1)
        T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
        Hm = T @ self.cam.K @ M
        warped = cv2.warpPerspective(canvas, Hm, (bw, bh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        mask = np.zeros((bh, bw), np.uint8)
        pts = np.round((poly - [x0, y0]) * 16).astype(np.int32)
        cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=4)
        if not mask.any():
            return False
        dst = self.img if target is None else target
        region = dst[y0:y1, x0:x1]
        if alpha >= 1.0:
            cv2.copyTo(warped, mask, region)
        else:
            blend = cv2.addWeighted(region, 1 - alpha, warped, alpha, 0.0)
            cv2.copyTo(blend, mask, region)
        if target is None:
            m = mask.view(bool)
            np.copyto(self.ids[y0:y1, x0:x1], owner, where=m)
            if alpha >= 1.0:
                if light is None and bw * bh < 1500:
                    # small things (handles, far doors): one light value at their centre is enough
                    cx, cy = (x0 + x1) // 2, (y0 + y1) // 2
                    light = float(self._light(rect, cx, cy, cx + 1, cy + 1)[0, 0])
                np.copyto(self.light[y0:y1, x0:x1], self._light(rect, x0, y0, x1, y1) if light is None else light, where=m)
        return True

    def _light(self, rect: Rect3D, x0, y0, x1, y1) -> np.ndarray:
        """Brightness from the depth of the plane through ``rect`` at each pixel of the box."""
        U, V = rect.U, rect.V
        n = np.array([U[1] * V[2] - U[2] * V[1], U[2] * V[0] - U[0] * V[2], U[0] * V[1] - U[1] * V[0]])
        nc = self.cam.R @ n
        dc = float(nc @ (self.cam.R @ (rect.O - self.cam.C)))
        # depth z of the plane along each pixel ray: z = dc / (nc . ray); light ~ 1 / (1 + (z/f)^2)
        # written as denom^2 / (denom^2 + (dc/f)^2) to stay finite at grazing angles
        # the light is smooth: evaluate it on every 4th pixel of large boxes and upsample
        step = 4 if (x1 - x0) * (y1 - y0) > 4000 else 1
        denom = float(nc[0]) * self.ru[:, x0:x1:step] + float(nc[1]) * self.rv[y0:y1:step] + float(nc[2])
        k = (dc / self.falloff) ** 2
        light = (self.ambient + (1 - self.ambient) * (d2 := denom * denom) / (d2 + k)).astype(np.float32, copy=False)
        if step > 1:
            light = cv2.resize(light, (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
        return light


# ------------------------------------------------------------------------------ walls of a layout
class Wall:
    """A vertical wall: starts at ``p0`` (floor level), runs along unit ``t`` for ``length``
    metres, normal ``n`` points into the camera's room. ``height`` metres tall."""

    def __init__(self, name, p0, t, n, length, height):
        self.name = name
        self.p0, self.t, self.n = (np.asarray(v, np.float64) for v in (p0, t, n))
        self.length, self.height = length, height
        self.slots: list[tuple[float, float]] = []  # occupied [s0, s1] intervals

    def rect(self, s0: float, s1: float, y0: float, y1: float, offset: float = 0.0) -> Rect3D:
        """Rectangle on the wall from s0..s1 along it, heights y0..y1, ``offset`` in front."""
        O = self.p0 + self.t * s0 + np.array([0, y1, 0]) + self.n * offset
        return Rect3D(O, self.t * (s1 - s0), np.array([0, -(y1 - y0), 0.0]))

    def free(self, s0: float, s1: float) -> bool:
        if s0 < 0.05 or s1 > self.length - 0.05:
            return False
        return all(s1 + 0.1 < a or s0 - 0.1 > b for a, b in self.slots)


def _layout(d: _Draw):
    """Room or corridor walls and the camera. Returns (walls, floor, ceiling rects, camera, kind)."""
    env = d.env
    hc = d.u(env.ceiling_height)
    corridor = d.p(env.corridor_prob)
    if corridor:
        wdt, dep = d.u(env.corridor_width), d.u(env.corridor_length)
        cx = d.u([-0.25, 0.25]) * wdt
        cz = d.u([0.3, 1.5])
        yaw = d.u([-12, 12]) if d.p(0.7) else d.u(env.camera_yaw) * 0.6
    else:
        wdt, dep = d.u(env.room_width), d.u(env.room_depth)
        cx = d.u([-0.3, 0.3]) * wdt
        cz = d.u([0.3, 0.5]) * min(dep * 0.4, 1.5)
        yaw = d.u(env.camera_yaw)
    xl, xr = -wdt / 2, wdt / 2
    walls = [
        Wall("back", [xl, 0, dep], [1, 0, 0], [0, 0, -1], wdt, hc),
        Wall("left", [xl, 0, -1.0], [0, 0, 1], [1, 0, 0], dep + 1.0, hc),
        Wall("right", [xr, 0, dep], [0, 0, -1], [-1, 0, 0], dep + 1.0, hc),
    ]
    floor = Rect3D([xl, 0, dep], [wdt, 0, 0], [0, 0, -(dep + 1.0)])
    ceil = Rect3D([xl, hc, -1.0], [wdt, 0, 0], [0, 0, dep + 1.0])
    cam = Camera([cx, d.u(env.camera_height), cz], yaw, d.u(env.camera_tilt), d.u(env.camera_roll), d.u(env.camera_fov))
    return walls, floor, ceil, cam, ("corridor" if corridor else "room")


# ------------------------------------------------------------------------------ doors
def door_leaf_texture(style: str, color: np.ndarray, w_m: float, h_m: float, gloss: float, rng: np.random.Generator,
                      handle_side: int) -> np.ndarray:
    """Canvas of a door leaf (uint8 [ch, cw, 3]); ``handle_side`` 0 left / 1 right."""
    cw, ch = _canvas(w_m, h_m, ppm=_PX_PER_M_DOOR)
    base = np.empty((ch, cw, 3), np.float32)
    base[:] = color
    if style == "wood":
        n = _noise_crop("wood", ch, cw, rng, rng.uniform(0.8, 1.6)).T  # grain along the leaf's height
        base *= (1.0 + 0.3 * n)[..., None]
    else:
        base *= (1.0 + 0.04 * _noise_crop("smooth", cw, ch, rng))[..., None]
    shade_d = color * 0.72
    shade_l = np.minimum(color * 1.12 + 0.03, 1.0)
    px = lambda fx, fy: (int(fx * cw), int(fy * ch))  # noqa: E731

    def panel(fx0, fy0, fx1, fy1):
        x0, y0 = px(fx0, fy0)
        x1, y1 = px(fx1, fy1)
        e = max(1, cw // 40)
        base[y0:y1, x0:x0 + e] = shade_d
        base[y0:y0 + e, x0:x1] = shade_d
        base[y0:y1, x1 - e:x1] = shade_l
        base[y1 - e:y1, x0:x1] = shade_l

    if style == "panel2":
        panel(0.16, 0.07, 0.84, 0.45)
        panel(0.16, 0.53, 0.84, 0.93)
    elif style == "panel4":
        for fy0, fy1 in ((0.07, 0.45), (0.53, 0.93)):
            panel(0.13, fy0, 0.46, fy1)
            panel(0.54, fy0, 0.87, fy1)
    elif style == "glass":
        x0, y0 = px(0.18, 0.08)
        x1, y1 = px(0.82, 0.62 if rng.random() < 0.6 else 0.9)
        glass = _mix(np.array([0.85, 0.8, 0.7], np.float32), color, 0.2)
        grad = np.linspace(1.05, 0.8, y1 - y0, dtype=np.float32)[:, None, None]
        base[y0:y1, x0:x1] = glass * grad
        e = max(1, cw // 30)
        base[y0:y1, x0:x0 + e] = shade_d
        base[y0:y1, x1 - e:x1] = shade_d
    elif style == "metal":
        x0, y0 = px(0.0, 0.86)
        base[y0:, :] = np.minimum(color * 0.6 + 0.35, 1)  # kick plate
        gloss = max(gloss, 0.25)
    if gloss > 0:
        # a soft specular band: glossy paint reflects the ceiling lights
        xs = np.arange(cw, dtype=np.float32)
        c = rng.uniform(0.2, 0.8) * cw
        band = np.exp(-((xs - c) / (0.12 * cw)) ** 2) * gloss
        ys = np.linspace(1.0, 0.4, ch, dtype=np.float32)
        base += (band[None, :] * ys[:, None])[..., None]
    # the seam between leaf and frame
    e = max(1, cw // 50)
    base[:, :e] *= 0.6
    base[:, -e:] *= 0.6
    base[:e] *= 0.6
    # handle at 1.0 m: a lever of metal, a dark plate shadow
    hx = int((0.86 if handle_side else 0.14) * cw)
    hy = int((1.0 - 1.0 / h_m) * ch)
    metal = np.array([0.75, 0.75, 0.72], np.float32) if rng.random() < 0.7 else np.array([0.15, 0.2, 0.6], np.float32)
    s = max(1, cw // 30)
    base[hy - 2 * s:hy + 3 * s, hx - s:hx + s + 1] = color * 0.5
    lever = int(0.12 * cw) * (-1 if handle_side else 1)
    lx0, lx1 = sorted((hx, hx + lever))
    base[hy - s:hy + s, lx0:lx1] = metal
    return _to_u8(base)


def _interior(scene: Scene, d: _Draw, wall: Wall, s0: float, s1: float, hgt: float, opening: np.ndarray,
              canvas_leaf: np.ndarray, hinge_left: bool, angle: float, owner: int, light_gain: float,
              jamb_color: np.ndarray) -> None:
    """Draw the room behind an open door (its floor, walls, ceiling, maybe furniture), the leaf
    swung ``angle`` degrees into it and the jambs (the wall's thickness), masked to the
    ``opening`` (full-frame uint8 mask)."""
    env, rng = d.env, d.rng
    tmp = np.zeros((H, W, 3), np.uint8)
    back = -wall.n
    thick = d.u([0.1, 0.2])  # wall thickness: the jambs of the opening
    depth = d.u([2.0, 5.0])
    iw = (s1 - s0) + d.u([1.0, 4.0])
    c0 = s0 - d.u([0.2, 0.8]) * (iw - (s1 - s0))
    hc = wall.height
    p0 = wall.p0 + wall.t * c0 + back * thick  # interior room's near-left corner at floor level
    wc = d.color(env.interior_colors)
    fc = d.color(env.floor_colors)
    # faces, far to near: back wall, side walls, floor, ceiling (convex room: order is safe)
    faces = [
        (Rect3D(p0 + back * depth + [0, hc, 0], wall.t * iw, [0, -hc, 0]), surface_texture("plain", wc, iw, hc, rng)),
        (Rect3D(p0 + [0, hc, 0], back * depth, [0, -hc, 0]), surface_texture("plain", wc * 0.9, depth, hc, rng)),
        (Rect3D(p0 + wall.t * iw + [0, hc, 0], back * depth, [0, -hc, 0]), surface_texture("plain", wc * 0.85, depth, hc, rng)),
        (Rect3D(p0 + back * depth, wall.t * iw, -back * depth), surface_texture(d.pick(env.floor_textures), fc, iw, depth, rng)),
        (Rect3D(p0 + [0, hc, 0], wall.t * iw, back * depth), surface_texture("plain", np.minimum(wc * 1.1, 1), iw, depth, rng)),
    ]
    for rect, cv in faces:
        scene.draw(rect, cv, target=tmp)
    # a window or furniture block on the back wall makes the room readable
    if rng.random() < 0.6:
        a = d.u([0.1, 0.6])
        fur = Rect3D(p0 + back * (depth - 0.01) + wall.t * (a * iw) + [0, d.u([0.8, 2.0]), 0], wall.t * d.u([0.5, 1.2]), [0, -d.u([0.6, 1.2]), 0])
        col = d.color([[[0, 360], [0.1, 0.6], [0.2, 0.8]]]) if rng.random() < 0.6 else np.array([0.95, 0.9, 0.8], np.float32)
        scene.draw(fur, surface_texture("plain", col, 1, 1, rng), target=tmp)
    # the leaf: hinged on one jamb, swung into the room
    th = math.radians(angle)
    if hinge_left:
        hinge = wall.p0 + wall.t * s0
        direction = wall.t * math.cos(th) + back * math.sin(th)
    else:
        hinge = wall.p0 + wall.t * s1
        direction = -wall.t * math.cos(th) + back * math.sin(th)
    wl = s1 - s0
    leaf = Rect3D(hinge + [0, hgt, 0] + back * (thick + 0.02), direction * wl, [0, -hgt, 0])
    if not hinge_left:
        canvas_leaf = canvas_leaf[:, ::-1]
    # the leaf faces away from the interior light: slightly darker
    scene.draw(leaf, np.ascontiguousarray((canvas_leaf * 0.85).astype(np.uint8)), target=tmp)
    # jambs and lintel (nearest, drawn last): side faces of the hole, shaded differently
    top = [0, hgt, 0]
    for s_edge, shade in ((s0, 0.8), (s1, 0.7)):
        jamb = Rect3D(wall.p0 + wall.t * s_edge + top, back * thick, [0, -hgt, 0])
        scene.draw(jamb, surface_texture("plain", jamb_color * shade, thick, hgt, rng), target=tmp)
    lintel = Rect3D(wall.p0 + wall.t * s0 + top, wall.t * (s1 - s0), back * thick)
    scene.draw(lintel, surface_texture("plain", jamb_color * 0.6, s1 - s0, thick, rng), target=tmp)
    sill = Rect3D(wall.p0 + wall.t * s0 + back * thick, wall.t * (s1 - s0), -back * thick)
    scene.draw(sill, surface_texture("plain", _mix(jamb_color, fc, 0.5) * 0.9, s1 - s0, thick, rng), target=tmp)
    cv2.copyTo(tmp, opening, scene.img)
    m = opening.view(bool)
    np.copyto(scene.ids, owner, where=m)
    np.copyto(scene.light, light_gain, where=m)


def _draw_door(scene: Scene, d: _Draw, wall: Wall, wall_color: np.ndarray, s0: float, owner: int) -> dict | None:
    env, rng = d.env, d.rng
    dw, dh = d.u(env.door_width), d.u(env.door_height)
    fw = d.u(env.frame_width)
    s1 = s0 + dw
    if not wall.free(s0 - fw, s1 + fw):
        return None
    wall.slots.append((s0 - fw, s1 + fw))
    outer = wall.rect(s0 - fw, s1 + fw, 0.0, dh + fw, offset=0.003)
    poly = scene.polygon(outer)
    if poly is None:
        return None
    full_area = abs(cv2.contourArea(poly.astype(np.float32)))
    # colours: door blended towards the wall (low-contrast buildings), frame likewise
    dcol = _mix(d.color(env.door_colors), wall_color * rng.uniform(0.92, 1.08), d.u(env.door_wall_blend))
    fcol = d.color(env.frame_colors) if rng.random() < 0.75 else dcol * rng.uniform(0.7, 1.0)
    fcol = _mix(wall_color, fcol, d.u(env.frame_contrast))
    fcan = surface_texture("plain", fcol, dw + 2 * fw, dh + fw, rng)
    # casing relief: a dark outer edge (its shadow on the wall) and a lit bevel inside it
    e = max(1, fcan.shape[1] // 40)
    fcan[:, :e] = fcan[:, :e] // 2
    fcan[:, -e:] = fcan[:, -e:] // 2
    fcan[:e] = fcan[:e] // 2
    if not scene.draw(outer, fcan, owner=owner):
        wall.slots.pop()
        return None
    style = d.pick(env.door_styles)
    hinge_left = rng.random() < 0.5
    leaf_can = door_leaf_texture(style, np.clip(dcol, 0, 1), dw, dh, d.u(env.door_gloss), rng, handle_side=0 if not hinge_left else 1)
    opening_rect = wall.rect(s0, s1, 0.0, dh, offset=0.004)
    is_open = d.p(env.open_prob)
    angle = 0.0
    if is_open:
        angle = d.u(env.open_angle)
        # mask of the opening (the wall's hole), in the frame
        opening = np.zeros((H, W), np.uint8)
        p = scene.polygon(opening_rect)
        if p is not None:
            cv2.fillPoly(opening, [np.round(p * 16).astype(np.int32)], 1, shift=4)
        _interior(scene, d, wall, s0, s1, dh, opening, leaf_can, hinge_left, angle, owner, d.u(env.interior_gain), fcol)
    else:
        scene.draw(opening_rect, leaf_can, owner=owner)
    # threshold / floor shadow under the door
    return {"owner": owner, "open": is_open, "angle": round(angle, 1), "wall": wall.name, "style": style, "full_area": float(full_area)}


# ------------------------------------------------------------------------------ distractors
def _furniture_front(kind: str, color: np.ndarray, w_m: float, h_m: float, rng: np.random.Generator) -> np.ndarray:
    """Front of a cabinet / wardrobe / flush panel: leaves with handles, like doors but not."""
    tex = "wood" if rng.random() < 0.4 else "plain"
    can = surface_texture(tex, color, w_m, h_m, rng).astype(np.float32) / 255
    ch, cw = can.shape[:2]
    if kind in ("cabinet", "wardrobe"):
        leaves = 2 if (w_m > 0.7 or rng.random() < 0.5) else 1
        line = color * 0.55
        for i in range(1, leaves):
            can[:, int(i * cw / leaves)] = line
        can[:max(1, ch // 40)] = line
        can[-max(1, ch // 40):] = line
        metal = np.array([0.7, 0.7, 0.7], np.float32)
        hy0 = int(ch * (0.4 if kind == "wardrobe" else 0.15))
        hy1 = hy0 + max(2, ch // 8)
        for i in range(leaves):
            side = 1 if (i == 0 and leaves == 2) else 0
            hx = int((i + (0.9 if side else 0.1)) * cw / leaves)
            can[hy0:hy1, max(0, hx - 1):hx + 1] = metal
        if kind == "cabinet" and rng.random() < 0.5:
            can[int(ch * 0.3)] = line  # a drawer line
    return _to_u8(can)


def _sky(w_m, h_m, rng) -> np.ndarray:
    cw, ch = _canvas(w_m, h_m)
    top = hsv_to_bgr(rng.uniform(190, 230), rng.uniform(0.1, 0.5), rng.uniform(0.8, 1.0))
    bot = hsv_to_bgr(rng.uniform(60, 140), rng.uniform(0.1, 0.5), rng.uniform(0.3, 0.8)) if rng.random() < 0.6 else top * 0.9
    t = np.linspace(0, 1, ch, dtype=np.float32)[:, None, None]
    img = np.broadcast_to(top * (1 - t) + bot * t, (ch, cw, 3)).copy()
    img *= (1.0 + 0.15 * _noise_crop("blotch", cw, ch, rng))[..., None]
    return _to_u8(img)


def _draw_distractor(scene: Scene, d: _Draw, wall: Wall, wall_color: np.ndarray, kind: str, s0: float) -> bool:
    env, rng = d.env, d.rng
    if kind == "cabinet":
        w, h, y0, prot = d.u([0.5, 1.6]), d.u([0.7, 1.0]), 0.0, d.u([0.35, 0.6])
    elif kind == "wardrobe":
        w, h, y0, prot = d.u([0.7, 1.5]), d.u([1.7, 2.2]), 0.0, d.u([0.45, 0.65])
    elif kind == "window":
        w, y0 = d.u([0.7, 1.8]), d.u([0.7, 1.0])
        h, prot = min(d.u([1.0, 1.5]), wall.height - y0 - 0.15), 0.0
    elif kind == "picture":
        w, h = d.u([0.35, 1.1]), d.u([0.3, 0.9])
        y0, prot = d.u([1.2, 1.6]) - h / 2 + 0.3, 0.0
    elif kind == "glass_partition":
        w, h, y0, prot = d.u([1.2, 3.5]), wall.height, 0.0, 0.0
    else:  # panel: a flush rectangle off the floor (notice board, service hatch, wall panel)
        w, h, y0, prot = d.u([0.5, 1.4]), d.u([0.8, 1.5]), d.u([0.35, 0.8]), 0.0
    s1 = s0 + w
    if not wall.free(s0, s1):
        return False
    wall.slots.append((s0, s1))
    if kind in ("cabinet", "wardrobe"):
        col = d.color(env.door_colors) if rng.random() < 0.5 else d.color([[[0, 360], [0.0, 0.4], [0.3, 0.95]]])
        # far faces first: top, the side facing the camera, then the front
        top = Rect3D(wall.p0 + wall.t * s0 + [0, h, 0], wall.t * w, wall.n * prot)
        scene.draw(top, surface_texture("plain", col * 1.1, w, prot, rng))
        to_cam = scene.cam.C - (wall.p0 + wall.t * (s0 + w / 2))
        se = s1 if (to_cam @ wall.t) > w / 2 else s0
        side = Rect3D(wall.p0 + wall.t * se + [0, h, 0], wall.n * prot, [0, -h, 0])
        scene.draw(side, surface_texture("plain", col * 0.8, prot, h, rng))
        front = wall.rect(s0, s1, 0.0, h, offset=prot)
        scene.draw(front, _furniture_front(kind, col, w, h, rng))
    elif kind == "window":
        fr = d.u([0.04, 0.08])
        scene.draw(wall.rect(s0, s1, y0, y0 + h, 0.003), surface_texture("plain", np.array([0.92, 0.92, 0.9], np.float32) * rng.uniform(0.8, 1.0), w, h, rng))
        glass = wall.rect(s0 + fr, s1 - fr, y0 + fr, y0 + h - fr, 0.004)
        sky = _sky(w, h, rng).astype(np.float32)
        ch, cw = sky.shape[:2]
        mull = np.array([230, 230, 228], np.float32)
        if rng.random() < 0.7:
            sky[:, cw // 2 - 1:cw // 2 + 1] = mull
        if rng.random() < 0.5:
            sky[ch // 2 - 1:ch // 2 + 1] = mull
        scene.draw(glass, sky.astype(np.uint8), light=d.u([1.0, 1.4]))
    elif kind == "picture":
        fr = d.u([0.02, 0.06])
        fcol = d.color([[[0, 360], [0.0, 0.6], [0.05, 0.9]]])
        scene.draw(wall.rect(s0, s1, y0, y0 + h, 0.003), surface_texture("plain", fcol, w, h, rng))
        art = _sky(w, h, rng) if rng.random() < 0.5 else surface_texture("concrete", d.color([[[0, 360], [0.2, 0.8], [0.2, 0.9]]]), w, h, rng)
        scene.draw(wall.rect(s0 + fr, s1 - fr, y0 + fr, y0 + h - fr, 0.004), art)
    elif kind == "glass_partition":
        # translucent glass in the wall: the room behind shows through, tinted; mullions
        # every ~1 m make it look like a row of glass doors
        behind = d.color(env.interior_colors)
        glass = _mix(behind, np.array([0.85, 0.8, 0.72], np.float32), d.u([0.3, 0.6]))
        g = surface_texture("stucco", glass, w, h, rng).astype(np.float32)
        ch, cw = g.shape[:2]
        # reflections: a few soft diagonal bright streaks
        yy, xx = np.mgrid[0:ch, 0:cw].astype(np.float32)
        phase = (xx + 0.6 * yy) / max(cw, 1) * d.u([6.0, 14.0]) + d.u([0, 6.3])
        g *= (1.0 + 0.12 * np.sin(phase))[..., None]
        frame_c = np.array([0.3, 0.3, 0.32], np.float32) * 255 if rng.random() < 0.5 else np.array([225, 225, 222], np.float32)
        step = max(4, int(cw / max(1, round(w / d.u([0.8, 1.3])))))
        e = max(2, cw // 60)
        for x in range(0, cw, step):
            g[:, x:x + e] = frame_c
        g[:, -e:] = frame_c
        g[:2 * e] = frame_c
        g[-3 * e:] = frame_c
        if rng.random() < 0.6:
            yy0 = int(ch * (1 - 1.0 / h))
            g[yy0:yy0 + e] = frame_c
        scene.draw(wall.rect(s0, s1, 0.0, h, 0.003), cv2.convertScaleAbs(g), alpha=d.u([0.8, 0.95]))
    else:
        col = _mix(d.color(env.door_colors), wall_color, rng.uniform(0.0, 0.5))
        scene.draw(wall.rect(s0, s1, y0, y0 + h, 0.003), surface_texture("plain", col, w, h, rng))
    return True


# ------------------------------------------------------------------------------ occluders
def _occluder(scene: Scene, d: _Draw) -> None:
    """A near object at a border or corner (chair, person, post, table edge): hides part of
    whatever is behind it, including doors."""
    rng = d.rng
    kind = d.pick(d.env.occluder_types)
    col = d.color([[[0, 360], [0.0, 0.6], [0.05, 0.6]]])
    mask = np.zeros((H, W), np.uint8)
    side = int(rng.integers(2))
    if kind == "post":
        w = int(rng.uniform(15, 60))
        x0 = int(rng.uniform(-w * 0.5, 0)) if side == 0 else int(W - rng.uniform(w * 0.5, w))
        cv2.rectangle(mask, (x0, 0), (x0 + w, H), 1, -1)
    elif kind == "blob":
        cx = int(rng.uniform(0, W * 0.25)) if side == 0 else int(rng.uniform(W * 0.75, W))
        cy = int(rng.uniform(H * 0.6, H))
        cv2.ellipse(mask, (cx, cy), (int(rng.uniform(30, 90)), int(rng.uniform(40, 110))), float(rng.uniform(0, 180)), 0, 360, 1, -1)
    elif kind == "bar":
        y0 = int(rng.uniform(H * 0.75, H * 0.92))
        cv2.rectangle(mask, (0, y0), (W, H), 1, -1)
    else:
        pts = np.array([[0, 0], [int(rng.uniform(40, 130)), 0], [0, int(rng.uniform(40, 120))]])
        if side:
            pts[:, 0] = W - pts[:, 0]
        if rng.random() < 0.5:
            pts[:, 1] = H - pts[:, 1]
        cv2.fillConvexPoly(mask, pts.astype(np.int32), 1)
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    m = mask.view(bool)
    grad = np.linspace(0.8, 1.1, H, dtype=np.float32)[y0:y1, None]
    shade = grad * (1 + 0.1 * _noise_crop("smooth", x1 - x0, y1 - y0, rng))
    tex = _tint(shade, col)
    cv2.copyTo(tex, mask[y0:y1, x0:x1], scene.img[y0:y1, x0:x1])
    scene.ids[m] = 0
    scene.light[m] = scene.ambient + 0.2


# ------------------------------------------------------------------------------ the frame
def frame_rng(env: Environment, seed: int) -> np.random.Generator:
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return np.random.default_rng(np.random.SeedSequence([int(env.seed), int(seed)]))


def render_frame(env: Environment, seed: int) -> Sample:
    """One frame of ``env``: BGR uint8 [240, 320, 3], boxes float32 [n, 4] pixel xyxy, labels
    (0 closed, 1 open), difficult flags, ``meta`` = {env, seed, layout, doors, distractors}."""
    rng = frame_rng(env, seed)
    d = _Draw(env, rng)
    walls, floor, ceil, cam, layout = _layout(d)
    scene = Scene(cam, d.u(env.falloff_dist), d.u(env.ambient))

    # --- shell: floor, ceiling, walls (inside a convex box no wall hides another)
    wall_color = d.color(env.wall_colors)
    wall_tex = d.pick(env.wall_textures)
    wall_cans = {}
    skirting = d.p(env.skirting_prob)
    handrail = d.p(env.handrail_prob)
    skirt_col = d.color(env.frame_colors)
    rail_col = d.color([[[0, 360], [0.0, 0.5], [0.3, 0.95]]])
    for w in walls:
        can = surface_texture(wall_tex, wall_color * rng.uniform(0.9, 1.05), w.length, w.height, rng)
        ch = can.shape[0]
        ys = np.linspace(0.0, 1.0, ch, dtype=np.float32)
        can = (can * (1.0 - 0.25 * np.clip((ys - 0.8) / 0.2, 0, 1) ** 2)[:, None, None]).astype(np.uint8)  # contact shadow
        if skirting:
            k = max(2, int(ch * 0.1 / w.height))
            can[-k:] = _to_u8(skirt_col)
        if handrail:
            y = int(ch * (1 - 0.9 / w.height))
            k = max(2, int(ch * 0.06 / w.height))
            can[y:y + k] = _to_u8(rail_col)
            can[y + k:y + k + 1] = _to_u8(rail_col * 0.5)
        wall_cans[w.name] = can
    scene.draw(floor, surface_texture(d.pick(env.floor_textures), d.color(env.floor_colors), floor.U[0], -floor.V[2], rng))
    ceil_can = surface_texture(d.pick(env.ceiling_textures), d.color(env.ceiling_colors), ceil.U[0], ceil.V[2], rng)
    if d.p(0.7):
        # ceiling lights: bright panels every few metres along the depth
        ch, cw = ceil_can.shape[:2]
        ppm = ch / ceil.V[2]
        spacing, pw, pl = d.u([2.2, 4.0]), d.u([0.3, 0.6]), d.u([0.6, 1.2])
        x0 = int((ceil.U[0] / 2 - pw / 2 + d.u([-0.3, 0.3]) * ceil.U[0] / 2) * ppm)
        z = d.u([0.5, 2.0])
        while z < ceil.V[2] - pl:
            ceil_can[int(z * ppm):int((z + pl) * ppm), max(0, x0):max(0, x0 + int(pw * ppm))] = 255
            z += spacing
    scene.draw(ceil, ceil_can)
    visible = []
    for w in walls:
        if scene.draw(w.rect(0, w.length, 0, w.height), wall_cans[w.name]):
            visible.append(w)

    # --- doors and distractors: slots on visible walls, each aimed into the view
    n_doors = int(d.pick(dict(enumerate(env.doors_per_frame))))
    n_dis = int(rng.poisson(env.distractor_rate))
    # doors first: furniture standing in front of a wall is drawn later and may hide a door
    items = ["door"] * n_doors + ["dis"] * n_dis
    doors, distractors = [], []
    for item in items:
        for _ in range(8):  # a few tries to find a free slot that lands in view
            if not visible:
                break
            w = visible[int(rng.integers(len(visible)))]
            s0 = _slot_in_view(scene, w, rng)
            if s0 is None:
                continue
            if item == "door":
                info = _draw_door(scene, d, w, wall_color, s0, owner=len(doors) + 1)
                if info is not None:
                    doors.append(info)
                    break
            else:
                kind = d.pick(env.distractor_types)
                if _draw_distractor(scene, d, w, wall_color, kind, s0):
                    distractors.append(kind)
                    break

    if d.p(env.occluder_prob):
        _occluder(scene, d)

    # --- ground truth from the id map: visible extent, clipped to the image
    boxes, labels, difficult, kept = [], [], [], []
    for info in doors:
        own = (scene.ids == info["owner"]).view(np.uint8)
        count = cv2.countNonZero(own)
        if count < 6:
            continue
        bx, by, bw, bh = cv2.boundingRect(own)
        x0, y0, x1, y1 = float(bx), float(by), float(bx + bw), float(by + bh)
        if x1 - x0 < 2 or y1 - y0 < 3:
            continue
        vis = min(1.0, count / max(info["full_area"], 1.0))
        boxes.append([x0, y0, x1, y1])
        labels.append(1 if info["open"] else 0)
        difficult.append(vis < DIFFICULT_VISIBLE or (y1 - y0) < DIFFICULT_HEIGHT)
        kept.append({k: info[k] for k in ("wall", "style", "angle")} | {"visible": round(vis, 3)})

    img = _finish(scene, d)
    meta = {"env": env.name, "seed": int(seed), "layout": layout, "doors": kept, "distractors": distractors}
    return Sample(img, np.asarray(boxes, np.float32).reshape(-1, 4), np.asarray(labels, np.int64),
                  image_id=f"{env.name}-{seed}", difficult=np.asarray(difficult, bool), meta=meta)


def _slot_in_view(scene: Scene, wall: Wall, rng: np.random.Generator) -> float | None:
    """A position along ``wall`` whose point at 1 m height projects inside (or near) the frame."""
    for _ in range(6):
        s = float(rng.uniform(0.1, max(0.2, wall.length - 1.2)))
        p = wall.p0 + wall.t * (s + 0.5) + [0, 1.0, 0]
        pc = scene.cam.to_cam(p[None])[0]
        if pc[2] < 0.3:
            continue
        u = scene.cam.f * pc[0] / pc[2] + W / 2
        if -0.15 * W < u < 1.15 * W:
            return s
    return None


def _noise_frame(rng: np.random.Generator) -> np.ndarray:
    """[H, W, 3] float32 unit-variance noise: a window of the fixed bank at a random offset
    (a view, no copy; ~230k offsets, so frames do not share a noise pattern in practice)."""
    bank = _bank()["gauss"]
    o = int(rng.integers(0, bank.size - H * W * 3 + 1))
    return bank[o:o + H * W * 3].reshape(H, W, 3)


def _finish(scene: Scene, d: _Draw) -> np.ndarray:
    """Lighting, shadows, exposure, haze, then the sensor: noise, blur, JPEG."""
    env, rng = d.env, d.rng
    light = scene.light
    if d.p(env.shadow_prob):
        # a soft cast shadow (a person, a shelf) as a darkened polygon on a low-res map
        sm = np.ones((30, 40), np.float32)
        pts = (rng.random((4, 2)) * [40, 30]).astype(np.int32)
        cv2.fillConvexPoly(sm, cv2.convexHull(pts), float(rng.uniform(0.55, 0.85)))
        sm = cv2.GaussianBlur(sm, (0, 0), float(rng.uniform(0.8, 2.5)))  # penumbra
        light = light * cv2.resize(sm, (W, H), interpolation=cv2.INTER_LINEAR)
    vig = d.u(env.vignette)
    if vig > 0:
        yy = (np.arange(H, dtype=np.float32)[:, None] - H / 2) / (H / 2)
        xx = (np.arange(W, dtype=np.float32)[None, :] - W / 2) / (W / 2)
        light = light * (1.0 - vig * 0.5 * (xx * xx + yy * yy))
    tint = d.u(env.light_tint)
    haze = d.u(env.haze)
    lf = light * np.float32(d.u(env.exposure) * (1.0 - haze))
    gain = cv2.merge([lf * np.float32(1 - tint), lf, lf * np.float32(1 + tint)])
    img = cv2.multiply(scene.img, gain, dtype=cv2.CV_32F)
    sigma = d.u(env.noise_sigma)
    if sigma > 0:
        # Gaussian sensor noise: a random crop of a fixed noise bank (drawing 230k normals per
        # frame would cost more than the whole render), per channel plus a shared luminance part
        img = cv2.scaleAdd(_noise_frame(rng), sigma, img)
    if haze > 0:
        img += np.float32(255.0 * haze)
    img = cv2.convertScaleAbs(img)  # saturating cast to uint8
    if d.p(env.blur_prob):
        img = cv2.GaussianBlur(img, (0, 0), d.u(env.blur_sigma))
    if d.p(env.motion_blur_prob):
        k = int(rng.integers(3, 8))
        kern = np.zeros((k, k), np.float32)
        kern[k // 2, :] = 1.0 / k
        img = cv2.filter2D(img, -1, kern)
    if d.p(env.jpeg_prob):
        q = int(round(d.u(env.jpeg_quality)))
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return img
