"""Views synthesised from the template frame alone (docs/appearance.md, section 5j): the pose-0
frame's pixels of both cameras are lifted, the object's points (the segmentation's) turned about
the vertical through their centroid by each angle, and the whole frame splatted back into the
same two cameras (z-buffer; empty pixels take their nearest filled pixel's colour and depth). The
network's features of those frames at each turned keypoint, where it is visible (its splatted
depth within 1 cm), become the keypoint's views. One view and no other pose is used. Matched on
poses 1-30 like the rest, c+f, with the product's surface too; `/2`: the turned frames' mean as
one view, weighing as much as the template's own.

usage: MUJOCO_GL=egl python novelviews.py ANGLES [FOLDER/RENDERING ...]
    ANGLES: comma-separated degrees, e.g. -30,-15,15,30 (rows: FOLDER/RENDERING, the GSO mug's five by
    default, `all` for the scan table's 30)
"""
import sys

import mujoco
import numpy as np
from scipy import ndimage
from ev import cached_scenes, SEED
from surface import RENDERINGS, ROWS, pose0_surface
from kdil_studio.bench import scans
from kdil_studio.bench.scenes import VOXEL_M
from kdil_studio.features.registry import get_extractor
from kdil_studio.geometry.cloud import View, lift_views
from kdil_studio.geometry.scene import view_normals
from kdil_studio.matching.pipeline import match
from kdil_studio.sim.cameras import add_depth_noise
from kdil_studio.template.model import mean_feature

EX = get_extractor("kdil-dense")
VISIBLE_M = 0.01


def pose0_frame(folder, rendering):
    """The pose-0 frame as cached_scenes renders it: [(rgb, noisy depth, object mask, camera)]."""
    spec = next(s for s in scans.SCANS if s.folder == folder)
    world = scans.ScanWorld(spec, rendering=rendering)
    world.set_pose(*scans.random_pose(spec.kind, np.random.default_rng([SEED, len(spec.folder)])))
    mujoco.mj_forward(world.model, world.data)
    views = world.render_views()
    rng = np.random.default_rng([SEED, 0])
    out = []
    for cam in world.cameras:
        v = views[cam.name]
        on = np.zeros(v.geom_id.shape, bool)
        valid = v.geom_id >= 0
        on[valid] = world.geom_object[v.geom_id[valid]] == 0
        out.append((v.rgb, add_depth_noise(v.depth_m, rng), on, cam))
    world.close()
    return out


def env_frame(env, role):
    """A simulated world's current frame as pose0_frame gives a scan's, object ``role``'s mask, with
    template_scene's depth noise (rng [0, TEMPLATE_SEED])."""
    from kdil_studio.bench.shipped_templates import TEMPLATE_SEED

    views = env.render_views()
    rng = np.random.default_rng([0, TEMPLATE_SEED])
    return [(views[c.name].rgb, add_depth_noise(views[c.name].depth_m, rng),
             env.segmentation(views[c.name].geom_id) == role, c) for c in env.cameras]


def splat(layers, cam):
    """(rgb (H, W, 3) uint8, depth (H, W) float32 m) of ``layers`` seen by ``cam``: a list of
    (points (N, 3), colours (N, 3)), each only filling the pixels the earlier ones left empty (the
    camera's own pixels first, so that its depth noise is not mixed with another camera's); nearest
    point wins within a layer; pixels left empty take their nearest filled pixel's colour and depth.
    Also returns the (H, W) bool mask of those filled pixels."""
    depth = np.zeros((cam.height, cam.width), np.float32)
    rgb = np.zeros((cam.height, cam.width, 3), np.uint8)
    for points, colours in layers:
        uv, z = cam.project(points)
        ok = np.isfinite(uv).all(axis=1) & (z > 0)
        u, v = np.round(uv[ok]).astype(int).T
        inside = (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        u, v, zz, col = u[inside], v[inside], z[ok][inside], colours[ok][inside]
        empty = depth[v, u] == 0
        u, v, zz, col = u[empty], v[empty], zz[empty], col[empty]
        order = np.argsort(-zz)                   # far first: the nearest point is written last
        depth[v[order], u[order]] = zz[order]
        rgb[v[order], u[order]] = col[order]
    holes = depth == 0
    _, (ii, jj) = ndimage.distance_transform_edt(holes, return_indices=True)
    return rgb[ii, jj], depth[ii, jj], holes


def synthesised(template, frame, angles, hole_gate=None):
    """(K lists of (D,) features): each keypoint's feature in the frame re-splatted with the object turned.
    ``hole_gate`` (radius px, share): keep a view only where, in every camera that sees the keypoint,
    at most that share of the pixels within the radius were filled holes."""
    pts, cols, obj, src = [], [], [], []
    for i, (rgb, depth, on, cam) in enumerate(frame):
        z = cam.depth_metres(depth)
        vv, uu = np.nonzero(np.isfinite(z) & (z > 0))
        pts.append(cam.unproject(np.stack([uu, vv], 1).astype(np.float32), z[vv, uu]))
        cols.append(rgb[vv, uu])
        obj.append(on[vv, uu])
        src.append(np.full(len(vv), i))
    pts, cols, obj, src = (np.concatenate(a) for a in (pts, cols, obj, src))
    centre = pts[obj].mean(axis=0)
    obs = [[] for _ in template.keypoints]
    kps = template.positions
    for deg in angles:
        a = np.deg2rad(deg)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], np.float32)
        turned = pts.copy()
        turned[obj] = (pts[obj] - centre) @ R.T + centre
        kp_t = (kps - centre) @ R.T + centre
        rendered = [splat([(turned[src == i], cols[src == i]), (turned[src != i], cols[src != i])], cam)
                    for i, (*_, cam) in enumerate(frame)]
        cams = [cam for *_, cam in frame]
        rgb = np.stack([r for r, _, _ in rendered])
        normals = np.stack([view_normals(z, c) for (_, z, _), c in zip(rendered, cams)]) if EX.uses_normals else None
        fmap = EX.extract(rgb, normals=normals).features
        cloud = lift_views([View(r, z, c, i, features=fmap[i]) for i, ((r, z, _), c) in enumerate(zip(rendered, cams))],
                           scans.SCAN_WORKSPACE, VOXEL_M)
        for k, p in enumerate(kp_t):
            seen, clean = False, True
            for (_, z, holes), c in zip(rendered, cams):
                uv, d = c.project(p[None])
                u, v = np.round(uv[0]).astype(int)
                here = bool(0 <= u < c.width and 0 <= v < c.height and abs(z[v, u] - d[0]) < VISIBLE_M)
                seen |= here
                if here and hole_gate is not None:
                    r = hole_gate[0]
                    clean &= bool(holes[max(v - r, 0):v + r + 1, max(u - r, 0):u + r + 1].mean() <= hole_gate[1])
            if seen and clean:
                near = np.argmin(np.linalg.norm(cloud.points - p, axis=1))
                obs[k].append(cloud.features[near])
    return obs


def halves(obs):
    """``obs`` as one view per keypoint, their mean: the turned frames together weigh as much as the template's own."""
    return [[mean_feature(np.stack(o))] if o else [] for o in obs]


def main(angles, rows):
    for folder, rendering in rows:
        template, kp_obj, items, T0 = cached_scenes(folder, rendering, 31)
        obs = synthesised(template, pose0_frame(folder, rendering), angles)
        surface = pose0_surface(folder, rendering, template)
        viewed, halved = template.with_views(obs), template.with_views(halves(obs))
        variants = {"c+f": template, "+synth": viewed, "+synth/2": halved, "c+f+surface": template.with_surface(surface),
                    "+synth+surface": viewed.with_surface(surface), "+synth/2+surface": halved.with_surface(surface)}
        err = {k: [] for k in variants}
        for cloud, truth, j, T in items:
            for k, t in variants.items():
                err[k].append(np.linalg.norm(match(t, cloud, seed=j).positions - truth, axis=1))
        cells = [f"{k} {100 * np.concatenate(e).mean():.2f}/{100 * np.mean(np.concatenate(e) < 0.03):.0f}"
                 for k, e in err.items()]
        print(f"{folder} {rendering} angles {angles} ({sum(map(len, obs))} views): " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main([float(a) for a in sys.argv[1].split(",")],
         ROWS if sys.argv[2:] == ["all"] else
         [tuple(a.split("/", 1)) for a in sys.argv[2:]] or [("mug_gso_cole_blue", r) for r in RENDERINGS])
