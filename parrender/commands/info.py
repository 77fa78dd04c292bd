"""``parrender info``: counts, bounds, normalization, tree shape, timings and what a PLY reader skipped."""

from __future__ import annotations

import argparse
import json

from parrender.commands.args import add_model_arguments, load_model_from_args
from parrender.text import printable

NAME = "info"
RENDERS = False
SURFACE_NAMES = {0: "open", 1: "closed", -1: "closed (wound clockwise)"}
"""``KdTree.closed_surface`` as ``info`` reports it."""


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``info`` to the command line."""
    parser = subparsers.add_parser(
        "info",
        help="model, kd-tree and cache statistics",
        description="Load (or build and cache) a model and print its statistics.",
    )
    add_model_arguments(parser)
    parser.add_argument("--json", action="store_true", help="print JSON instead of text")
    return parser


def run(args) -> int:
    """Print counts, bounds, normalization, tree shape and timings of a model, and what of a PLY file
    the reader skipped; for a PLY with nothing to draw (a point cloud), what the file holds."""
    import numpy as np

    from parrender.mesh.model import NoTrianglesError

    try:
        model = load_model_from_args(args)
    except NoTrianglesError as e:
        return _info_without_triangles(args, e)
    tree = model.tree
    tris = tree.leaf_index_count // 3
    verts = tree.leaf_vertex_count
    lo = tree.normalization.to_world(np.asarray(tree.node_lo[0], dtype=np.float64))
    hi = tree.normalization.to_world(np.asarray(tree.node_hi[0], dtype=np.float64))
    info = {
        "model": model.name,
        "source": model.source,
        "source_vertices": model.source_vertices,
        "source_triangles": model.source_triangles,
        "drawable": True,
        "tree_vertices": tree.vertex_count,
        "tree_triangles": tree.triangle_count,
        "has_colors": tree.has_colors,
        "surface": SURFACE_NAMES[tree.closed_surface],
        "world_bounds": [lo.tolist(), hi.tolist()],
        "normalization": {"center": list(tree.normalization.center), "scale": tree.normalization.scale},
        "tree": {
            "nodes": tree.node_count,
            "leaves": tree.leaf_count,
            "depth": tree.depth(),
            "axis_rule": tree.params.axis_rule,
            "max_leaf_triangles": tree.params.max_leaf_triangles,
            "leaf_triangles": _stats(tris),
            "leaf_vertices": _stats(verts),
            "vertex_duplication": tree.vertex_count / max(model.source_vertices, 1),
        },
        "lod": _lod_json(tree),
        "timings_s": model.timings,
        "cache": {
            "path": str(model.cache_path) if model.cache_path else None,
            "hit": model.cache_hit,
            "verified": model.verified,
        },
        "content_hash": model.content_hash,
        "comments": model.comments,
        "skipped": _skipped_json(_ply_header(model.source)),
    }
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    t = info["tree"]
    print(f"model        {info['model']}  ({printable(info['source'])})")
    print(
        f"source       {model.source_vertices:,} vertices, {model.source_triangles:,} triangles"
        f"{', colors' if tree.has_colors else ''}, {info['surface']} surface"
        f"{' (back faces skipped when seen from outside)' if tree.closed_surface else ''}"
    )
    print(
        f"tree         {tree.vertex_count:,} vertices ({t['vertex_duplication']:.3f}x, duplicated at leaf borders), "
        f"{tree.triangle_count:,} triangles"
    )
    print(f"bounds       min {_fmt3(lo)}  max {_fmt3(hi)}")
    print(f"normalized   center {_fmt3(tree.normalization.center)}  scale {tree.normalization.scale:.9g}")
    print(
        f"kd-tree      {t['nodes']} nodes, {t['leaves']} leaves, depth {t['depth']}, axis {t['axis_rule']}, "
        f"leaf cap {t['max_leaf_triangles']:,} triangles"
    )
    for label, key in (("leaf tris", "leaf_triangles"), ("leaf verts", "leaf_vertices")):
        s = t[key]
        print(
            f"{label:<12} min {s['min']:,}  median {s['median']:,.0f}  mean {s['mean']:,.1f}  max {s['max']:,}"
        )
    _print_lod(info["lod"])
    times = "  ".join(f"{k.removesuffix('_s')} {v * 1000:.1f} ms" for k, v in model.timings.items())
    print(f"timings      {times}")
    hit = "hit" if model.cache_hit else "built"
    print(
        f"cache        {model.cache_path or 'disabled'} ({hit}{', verified ' + model.verified if model.verified else ''})"
    )
    _print_skipped(info["skipped"])
    for comment in model.comments[:5]:
        print(f"comment      {printable(comment)}")
    return 0


def _lod_json(tree) -> dict | None:
    """The detail hierarchy (``mesh.lod``): per depth nodes, triangles and largest error, its build
    time and rate, and the bytes it adds (None for a tree without one)."""
    from parrender.mesh.lod import leaf_geometry_bytes, level_table, lod_bytes

    if not tree.has_lod:
        return None
    extra, leaves = lod_bytes(tree), leaf_geometry_bytes(tree)
    build_s = float(tree.lod_build_s)
    return {
        "levels": level_table(tree),
        "build_s": build_s,
        "source_triangles_per_s": tree.triangle_count / build_s if build_s > 0 else None,
        "extra_bytes": extra,
        "extra_ratio": extra / leaves if leaves else 0.0,
    }


def _print_lod(lod: dict | None) -> None:
    if lod is None:
        print("detail       none (built without the hierarchy)")
        return
    rate = lod["source_triangles_per_s"]
    print(
        f"detail       {len(lod['levels'])} levels, built in {lod['build_s'] * 1000:.0f} ms"
        f"{f' ({rate / 1e6:.2f}M source triangles/s)' if rate else ''}, {lod['extra_bytes']:,} extra bytes "
        f"({lod['extra_ratio']:.2f}x the leaf geometry)"
    )
    for row in lod["levels"]:
        print(
            f"  depth {row['depth']:<3} {row['nodes']:>5} nodes ({row['with_geometry']} drawable) "
            f"{row['triangles']:>12,} triangles  error <= {row['max_error']:.3g}"
        )


def _ply_header(source: str):
    """The header of the PLY file a loaded model came from (None for a synthetic model).

    Read again rather than kept from loading: on a cache hit the PLY body is never read, and the
    header (a few KiB) is all that what-was-skipped needs.
    """
    from parrender.mesh.ply import read_ply_header

    if source == "default" or source.startswith("synth:"):
        return None
    return read_ply_header(source)


def _skipped_json(header) -> dict:
    """``{"elements": [{name, count}], "properties": [{element, name, type}]}``: what the PLY reader
    does not use (both lists empty for a synthetic model or a file it uses whole)."""
    from parrender.mesh.ply import unused_parts

    if header is None:
        return {"elements": [], "properties": []}
    unused = unused_parts(header)
    return {
        "elements": [{"name": e.name, "count": e.count} for e in unused.elements],
        "properties": [
            {"element": el, "name": p.name, "type": ("list " if p.is_list else "") + p.type}
            for el, p in unused.properties
        ],
    }


def _print_skipped(skipped: dict) -> None:
    """The ``skipped`` line of ``info``'s text (none when nothing is skipped)."""
    parts = []
    if skipped["elements"]:
        parts.append("elements " + ", ".join(f"{e['name']} ({e['count']:,})" for e in skipped["elements"]))
    by_element: dict[str, list[str]] = {}
    for p in skipped["properties"]:
        by_element.setdefault(p["element"], []).append(p["name"])
    parts += [f"{el} properties {', '.join(names)}" for el, names in by_element.items()]
    if parts:
        print(f"skipped      {printable('; '.join(parts), 2000)}")


def _info_without_triangles(args, error) -> int:
    """``info`` for a PLY that holds no triangles: what is in it (exit 0, where render and bench refuse)."""
    import numpy as np

    mesh, header = error.mesh, error.header
    lo = hi = None
    if mesh.vertex_count:
        lo, hi = np.min(mesh.positions, axis=0), np.max(mesh.positions, axis=0)
    skipped = _skipped_json(header)
    skipped_names = {e["name"] for e in skipped["elements"]}
    info = {
        "model": mesh.name,
        "source": str(error.path),
        "source_vertices": mesh.vertex_count,
        "source_triangles": 0,
        "drawable": False,
        "elements": [{"name": e.name, "count": e.count} for e in header.elements],
        "world_bounds": None if lo is None else [lo.tolist(), hi.tolist()],
        "comments": mesh.comments,
        "skipped": skipped,
    }
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    used = ", ".join(f"{e.name} ({e.count:,})" for e in header.elements if e.name not in skipped_names)
    print(f"model        {info['model']}  ({printable(info['source'])})")
    print(
        f"source       {mesh.vertex_count:,} vertices, no triangles: nothing to draw "
        "(render and bench need triangles: faces or tristrips)"
    )
    print(f"used         {printable(used, 2000)}")
    if lo is not None:
        print(f"bounds       min {_fmt3(lo)}  max {_fmt3(hi)}")
    _print_skipped(skipped)
    for comment in mesh.comments[:5]:
        print(f"comment      {printable(comment)}")
    return 0


def _stats(values) -> dict:
    import numpy as np

    values = np.asarray(values)
    if values.size == 0:
        return {"min": 0, "median": 0, "mean": 0.0, "max": 0}
    return {
        "min": int(values.min()),
        "median": float(np.median(values)),
        "mean": float(values.mean()),
        "max": int(values.max()),
    }


def _fmt3(v) -> str:
    return "(" + ", ".join(f"{float(x):.6g}" for x in v) + ")"
