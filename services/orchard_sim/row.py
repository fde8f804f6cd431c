"""A row of trees whose stations overlap: each station's tree keeps only its own slice of the row
(``crop_tree``) and a frame renders the slices of the neighbouring stations too (``merge_trees``), so
fruit near a slice's edge is seen from two stations (and must be counted once)."""

from __future__ import annotations

import dataclasses

import numpy as np

from .scene import Scene
from .tree import Tree


def _index(obj, keep: np.ndarray):
    """A copy of an Apples / Leaves / Branches with only the rows ``keep`` (bool (n,))."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        out[f.name] = [x for x, k in zip(v, keep) if k] if isinstance(v, list) else np.asarray(v)[keep]
    return type(obj)(**out)


def _concat(objs: list):
    out = {}
    for f in dataclasses.fields(objs[0]):
        vs = [getattr(o, f.name) for o in objs]
        out[f.name] = [x for v in vs for x in v] if isinstance(vs[0], list) else np.concatenate(vs, axis=0)
    return type(objs[0])(**out)


def crop_tree(tree: Tree, y_lo_m: float, y_hi_m: float) -> Tree:
    """The tree with only what lies in ``y_lo_m <= y < y_hi_m`` (base frame, along the row)."""
    s = tree.scene_base
    ya, yl, yb = s.apples.centre[:, 1], s.leaves.centre[:, 1], s.branches.p0[:, 1]
    keep_a = (ya >= y_lo_m) & (ya < y_hi_m)
    scene = Scene(
        s.camera,
        _index(s.apples, keep_a),
        _index(s.leaves, (yl >= y_lo_m) & (yl < y_hi_m)),
        _index(s.branches, (yb >= y_lo_m) & (yb < y_hi_m)),
        s.background,
        s.light,
    )
    return Tree(scene, tree.apple_ids[keep_a], tree.seed, tree.T_base_camera0, list(tree.removed))


def merge_trees(trees: list[Tree], main: Tree) -> Tree:
    """One renderable tree of several (apples in the order of ``trees``, their ids kept); background,
    lighting and seed are ``main``'s (the station the camera is at)."""
    scenes = [t.scene_base for t in trees]
    scene = Scene(
        main.scene_base.camera,
        _concat([s.apples for s in scenes]),
        _concat([s.leaves for s in scenes]),
        _concat([s.branches for s in scenes]),
        main.scene_base.background,
        main.scene_base.light,
    )
    ids = np.concatenate([t.apple_ids for t in trees])
    return Tree(scene, ids, main.seed, main.T_base_camera0)
