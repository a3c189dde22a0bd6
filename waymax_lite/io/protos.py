"""Minimal protobuf schemas, built at runtime, for tf.Example and WOMD Scenario.

No `.proto` file is vendored: the message descriptors are written here from the
public field numbers (spec Appendix A, `tf.train.Example`) and compiled into a
private descriptor pool with `descriptor_pb2` + `message_factory`. Only the fields
the readers need are declared; everything else (e.g. lidar data in a Scenario,
lane neighbours) is kept by the runtime as unknown fields and ignored. Enums are
declared as int32 so that unknown enum values never vanish into unknown fields.
"""

from __future__ import annotations

import functools

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_F = descriptor_pb2.FieldDescriptorProto
_OPT, _REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_T = {
    "double": _F.TYPE_DOUBLE,
    "float": _F.TYPE_FLOAT,
    "int32": _F.TYPE_INT32,
    "int64": _F.TYPE_INT64,
    "bool": _F.TYPE_BOOL,
    "string": _F.TYPE_STRING,
    "bytes": _F.TYPE_BYTES,
}

_EXAMPLE_PKG = "waymax_lite_io.tf"
_SCENARIO_PKG = "waymax_lite_io.womd"


def _msg(file_proto, name, fields, oneofs=(), nested=()):
    """Adds a message `name` with `fields = [(name, number, type, label, oneof)]`."""
    m = file_proto.message_type.add()
    return _fill(m, name, fields, oneofs, nested, file_proto.package)


def _fill(m, name, fields, oneofs, nested, package):
    m.name = name
    for oneof in oneofs:
        m.oneof_decl.add().name = oneof
    for n in nested:
        nm = m.nested_type.add()
        _fill(nm, *n[:4], package)
        if len(n) > 4 and n[4]:
            nm.options.map_entry = True
    for fname, number, ftype, label, *rest in fields:
        f = m.field.add()
        f.name, f.number, f.label = fname, number, label
        if ftype in _T:
            f.type = _T[ftype]
        else:
            f.type = _F.TYPE_MESSAGE
            f.type_name = ftype if ftype.startswith(".") else f".{package}.{ftype}"
        if rest and rest[0] is not None:
            f.oneof_index = rest[0]
    return m


def _build(file_proto):
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file_proto)
    fd = pool.FindFileByName(file_proto.name)
    return {
        name: message_factory.GetMessageClass(desc)
        for name, desc in fd.message_types_by_name.items()
    }


@functools.cache
def example_classes() -> dict:
    """Message classes `Example`, `Features`, `Feature`, `FloatList`, ... ."""
    fp = descriptor_pb2.FileDescriptorProto(
        name="waymax_lite_io/tf_example.proto", package=_EXAMPLE_PKG, syntax="proto3"
    )
    _msg(fp, "BytesList", [("value", 1, "bytes", _REP)])
    _msg(fp, "FloatList", [("value", 1, "float", _REP)])
    _msg(fp, "Int64List", [("value", 1, "int64", _REP)])
    _msg(
        fp,
        "Feature",
        [
            ("bytes_list", 1, "BytesList", _OPT, 0),
            ("float_list", 2, "FloatList", _OPT, 0),
            ("int64_list", 3, "Int64List", _OPT, 0),
        ],
        oneofs=("kind",),
    )
    _msg(
        fp,
        "Features",
        [("feature", 1, f".{_EXAMPLE_PKG}.Features.FeatureEntry", _REP)],
        nested=[
            (
                "FeatureEntry",
                [("key", 1, "string", _OPT), ("value", 2, "Feature", _OPT)],
                (),
                (),
                True,
            )
        ],
    )
    _msg(fp, "Example", [("features", 1, "Features", _OPT)])
    return _build(fp)


@functools.cache
def scenario_classes() -> dict:
    """Message classes `Scenario`, `Track`, `ObjectState`, `MapFeature`, ... ."""
    fp = descriptor_pb2.FileDescriptorProto(
        name="waymax_lite_io/womd_scenario.proto",
        package=_SCENARIO_PKG,
        syntax="proto2",
    )
    _msg(fp, "MapPoint", [(n, i, "double", _OPT) for i, n in enumerate("xyz", 1)])
    _msg(
        fp,
        "ObjectState",
        [
            ("center_x", 2, "double", _OPT),
            ("center_y", 3, "double", _OPT),
            ("center_z", 4, "double", _OPT),
            ("length", 5, "float", _OPT),
            ("width", 6, "float", _OPT),
            ("height", 7, "float", _OPT),
            ("heading", 8, "float", _OPT),
            ("velocity_x", 9, "float", _OPT),
            ("velocity_y", 10, "float", _OPT),
            ("valid", 11, "bool", _OPT),
        ],
    )
    _msg(
        fp,
        "Track",
        [
            ("id", 1, "int32", _OPT),
            ("object_type", 2, "int32", _OPT),
            ("states", 3, "ObjectState", _REP),
        ],
    )
    _msg(
        fp,
        "RequiredPrediction",
        [("track_index", 1, "int32", _OPT), ("difficulty", 2, "int32", _OPT)],
    )
    _msg(
        fp,
        "TrafficSignalLaneState",
        [
            ("lane", 1, "int64", _OPT),
            ("state", 2, "int32", _OPT),
            ("stop_point", 3, "MapPoint", _OPT),
        ],
    )
    _msg(fp, "DynamicMapState", [("lane_states", 1, "TrafficSignalLaneState", _REP)])
    _msg(
        fp,
        "LaneCenter",
        [
            ("speed_limit_mph", 1, "double", _OPT),
            ("type", 2, "int32", _OPT),
            ("interpolating", 3, "bool", _OPT),
            ("polyline", 8, "MapPoint", _REP),
            ("entry_lanes", 9, "int64", _REP),
            ("exit_lanes", 10, "int64", _REP),
        ],
    )
    for name in ("RoadLine", "RoadEdge"):
        _msg(fp, name, [("type", 1, "int32", _OPT), ("polyline", 2, "MapPoint", _REP)])
    _msg(
        fp,
        "StopSign",
        [("lane", 1, "int64", _REP), ("position", 2, "MapPoint", _OPT)],
    )
    for name in ("Crosswalk", "SpeedBump", "Driveway"):
        _msg(fp, name, [("polygon", 1, "MapPoint", _REP)])
    _msg(
        fp,
        "MapFeature",
        [
            ("id", 1, "int64", _OPT),
            ("lane", 3, "LaneCenter", _OPT, 0),
            ("road_line", 4, "RoadLine", _OPT, 0),
            ("road_edge", 5, "RoadEdge", _OPT, 0),
            ("stop_sign", 7, "StopSign", _OPT, 0),
            ("crosswalk", 8, "Crosswalk", _OPT, 0),
            ("speed_bump", 9, "SpeedBump", _OPT, 0),
            ("driveway", 10, "Driveway", _OPT, 0),
        ],
        oneofs=("feature_data",),
    )
    _msg(
        fp,
        "Scenario",
        [
            ("timestamps_seconds", 1, "double", _REP),
            ("tracks", 2, "Track", _REP),
            ("objects_of_interest", 4, "int32", _REP),
            ("scenario_id", 5, "string", _OPT),
            ("sdc_track_index", 6, "int32", _OPT),
            ("dynamic_map_states", 7, "DynamicMapState", _REP),
            ("map_features", 8, "MapFeature", _REP),
            ("current_time_index", 10, "int32", _OPT),
            ("tracks_to_predict", 11, "RequiredPrediction", _REP),
        ],
    )
    return _build(fp)
