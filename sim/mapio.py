"""MapData to and from plain arrays (for episode logs): no pickles, exact round trip."""

from __future__ import annotations

import json

import numpy as np

from sim.roads import Lane, LaneKind, LineKind, MapData, Polyline, StopLine

FORMAT = "sparc-sim-map-1"


def map_to_arrays(map_data: MapData) -> dict[str, np.ndarray]:
    """Flat arrays: concatenated lane samples and polylines with offsets, plus a JSON header."""
    lanes = map_data.lanes
    lane_offsets = np.cumsum([0] + [len(lane.points) for lane in lanes])
    poly_offsets = np.cumsum([0] + [len(p.points) for p in map_data.polylines])
    header = {
        "format": FORMAT,
        "lanes": [
            {
                "key": list(lane.key),
                "width": lane.width,
                "speed_limit": lane.speed_limit,
                "kind": int(lane.kind),
                "successors": list(lane.successors),
                "left": lane.left,
                "right": lane.right,
            }
            for lane in lanes
        ],
        "stop_lines": [
            {"lane": s.lane, "signal": s.signal, "stop_sign": s.stop_sign} for s in map_data.stop_lines
        ],
    }
    return {
        "map_header": np.frombuffer(json.dumps(header).encode(), dtype=np.uint8),
        "map_lane_points": np.concatenate([lane.points for lane in lanes]),
        "map_lane_headings": np.concatenate([lane.headings for lane in lanes]),
        "map_lane_stations": np.concatenate([lane.stations for lane in lanes]),
        "map_lane_offsets": lane_offsets,
        "map_poly_points": np.concatenate([p.points for p in map_data.polylines]),
        "map_poly_kinds": np.array([int(p.kind) for p in map_data.polylines], dtype=np.int8),
        "map_poly_offsets": poly_offsets,
        "map_stop_segments": np.array([s.segment for s in map_data.stop_lines]).reshape(-1, 2, 2),
        "map_junctions": np.array(map_data.junctions).reshape(-1, 4, 2),
    }


def map_from_arrays(arrays: dict[str, np.ndarray]) -> MapData:
    header = json.loads(bytes(arrays["map_header"]).decode())
    if header.get("format") != FORMAT:
        raise ValueError(f"map format {header.get('format')!r}, expected {FORMAT!r}")
    lo = arrays["map_lane_offsets"]
    lanes = tuple(
        Lane(
            key=(str(info["key"][0]), str(info["key"][1]), int(info["key"][2])),
            points=arrays["map_lane_points"][lo[i] : lo[i + 1]],
            headings=arrays["map_lane_headings"][lo[i] : lo[i + 1]],
            stations=arrays["map_lane_stations"][lo[i] : lo[i + 1]],
            width=float(info["width"]),
            speed_limit=float(info["speed_limit"]),
            kind=LaneKind(info["kind"]),
            successors=tuple(int(s) for s in info["successors"]),
            left=info["left"],
            right=info["right"],
        )
        for i, info in enumerate(header["lanes"])
    )
    po = arrays["map_poly_offsets"]
    polylines = tuple(
        Polyline(LineKind(int(kind)), arrays["map_poly_points"][po[i] : po[i + 1]])
        for i, kind in enumerate(arrays["map_poly_kinds"])
    )
    stops = tuple(
        StopLine(int(s["lane"]), arrays["map_stop_segments"][i], bool(s["signal"]), bool(s["stop_sign"]))
        for i, s in enumerate(header["stop_lines"])
    )
    return MapData(
        lanes=lanes, polylines=polylines, stop_lines=stops, junctions=tuple(arrays["map_junctions"])
    )
