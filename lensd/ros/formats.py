"""ROS 2 messages over lensd's own zenoh session: no ROS install, no rclpy.

A ROS 2 robot sees lensd as a node that publishes

- ``geometry_msgs/msg/PoseWithCovarianceStamped`` on ``ros.topic`` (default ``lensd/pose``,
  relative: under ``ros.namespace``), from the pose track, once per bin, and never while the
  track is ``lost``;
- ``diagnostic_msgs/msg/DiagnosticArray`` on ``ros.diagnostics_topic`` (default
  ``/diagnostics``), from the daemon's ``lensd.status/1`` body, once per status period.

Two wire flavours (``ros.flavour``), both taken from the sources named in
``docs/protocol.md`` ("ROS 2"), and both built here from pure functions so that every byte
and every key is tested without a ROS graph:

``rmw_zenoh``
    ROS 2's own zenoh middleware (Humble 0.1.x, Jazzy 0.2.x, Kilted 0.6.x). Data key
    ``<domain>/<topic without leading and trailing '/'>/<pkg>::msg::dds_::<Name>_/<type hash>``
    where the hash is ``RIHS01_<sha256 hex>`` from Iron on and the literal
    ``TypeHashNotSupported`` on Humble; a subscriber matches the key exactly, so the distro
    must be right. Payload: CDR with its 4-byte encapsulation header. Every sample carries
    the 33-byte attachment rmw_zenoh's subscribers require (:func:`attachment`). Liveliness
    tokens (:func:`node_token`, :func:`publisher_token`) make the node and its publishers
    appear in ``ros2 node list`` / ``ros2 topic list``; data flows without them.

``bridge``
    zenoh-bridge-ros2dds beside a DDS ROS graph: the key is the ROS name without its leading
    ``/``, prefixed by the bridge's namespace when it has one (``ros.namespace``); no domain,
    type or hash in the key and no attachment; the same CDR payload.

Time stamps are ROS time from the wall clock: ``header.stamp`` is the wall-clock time at
which the bin was closed (its end, up to one device read, at most 50 ms), as ``sec`` and
``nanosec``.

CDR comes from ``rosbags`` (pure Python; the ``lensd[ros]`` extra), imported only when the
ROS output is switched on: :func:`load_typestore` raises :class:`lensd.errors.MissingPackageError`
without it, and the daemon then runs with the ROS output off and says why.
"""
from __future__ import annotations

import hashlib
import math
import os
import re
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

from lensd.errors import DataError, missing_package

# --- names and constants ------------------------------------------------------------------

FLAVOURS = ("rmw_zenoh", "bridge")
DISTROS = ("humble", "jazzy", "kilted")
POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
DIAGNOSTICS_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
PLACE_TYPE = "vision_msgs/msg/Classification"
"""The place estimate: top-k places as hypotheses (see :func:`place_hypotheses`)."""
INITIALPOSE_TYPE = POSE_TYPE
"""What RViz's "2D Pose Estimate" and AMCL's ``/initialpose`` carry; lensd subscribes to it."""

VISION_MSGS_DEFINITIONS = {
    # vision_msgs 4.x (Humble, Jazzy, Kilted; ros-perception/vision_msgs ros2 branch), fields
    # as in the .msg files (comments dropped: they do not enter the RIHS01 hash). Registered
    # with rosbags here because its type stores hold only the core interfaces.
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/Classification": "std_msgs/Header header\nvision_msgs/ObjectHypothesis[] results\n",
}
HUMBLE_TYPE_HASH = "TypeHashNotSupported"
"""What rmw_zenoh on Humble writes where later distros write the RIHS01 type hash."""

ATTACHMENT_BYTES = 33
"""int64 sequence number + int64 source timestamp (ns) + 0x10 + 16-byte GID."""

UNKNOWN_VARIANCE = 1.0e6
"""Variance written for a pose component lensd does not know (m² or rad²): large enough
that any fusing filter (robot_localization, a Nav2 initial pose) gives it no weight."""

MAX_DOMAIN_ID = 232
"""ROS 2's largest domain id (the DDS port formula's limit; rmw_zenoh takes the same ids)."""

# rmw_zenoh's QoS enums (rmw/types.h) and its default profile, against which the QoS field of
# a liveliness token is written (values equal to the default are left empty).
RELIABILITY_RELIABLE, RELIABILITY_BEST_EFFORT = 1, 2
DURABILITY_TRANSIENT_LOCAL, DURABILITY_VOLATILE = 1, 2
HISTORY_KEEP_LAST, HISTORY_KEEP_ALL = 1, 2
RMW_ZENOH_DEFAULT_QOS = (RELIABILITY_RELIABLE, DURABILITY_VOLATILE, HISTORY_KEEP_LAST, 42)
PUBLISHER_DEPTH = 10
"""lensd's publishers: reliable, volatile, keep-last 10 (rclcpp's usual publisher profile)."""

_TOKEN = r"[A-Za-z_][A-Za-z0-9_]*"
_NAMESPACE_RE = re.compile(rf"^(/{_TOKEN})*$")  # "" (root), "/a", "/a/b"
_TOPIC_RE = re.compile(rf"^(/|~/)?{_TOKEN}(/{_TOKEN})*$")
_NODE_RE = re.compile(rf"^{_TOKEN}$")


class RosError(DataError):
    """A ROS name, domain or message input that lensd cannot publish."""


# --- names: namespace, topic, node ------------------------------------------------------------


def namespace_problem(ns: str) -> str | None:
    """Why ``ns`` is not a ROS namespace lensd accepts ("" is the root), or None."""
    if ns in ("", "/"):
        return None
    if not _NAMESPACE_RE.match(ns):
        return ("must be empty (the root) or absolute: '/' then names of A-Z a-z 0-9 _ "
                "(not starting with a digit) joined by '/', no trailing '/'")
    return None


def topic_problem(name: str) -> str | None:
    """Why ``name`` is not a ROS topic name lensd accepts, or None. Relative (``lensd/pose``,
    resolved under the namespace), absolute (``/diagnostics``) or private (``~/pose``)."""
    if not _TOPIC_RE.match(name):
        return ("must be a ROS name: names of A-Z a-z 0-9 _ (not starting with a digit) joined by "
                "'/', optionally starting with '/' (absolute) or '~/' (under the node)")
    return None


def node_problem(name: str) -> str | None:
    if not _NODE_RE.match(name):
        return "must be one name of A-Z a-z 0-9 _, not starting with a digit"
    return None


def normalise_namespace(ns: str) -> str:
    """``""`` and ``"/"`` are the root ``"/"``; anything else is returned unchanged."""
    return "/" if ns in ("", "/") else ns


def resolve_topic(name: str, namespace: str, node: str) -> str:
    """The fully qualified ROS name: ``lensd/pose`` under ``/bot1`` is ``/bot1/lensd/pose``,
    ``/diagnostics`` stays, ``~/pose`` is ``/bot1/lensd/pose`` for node ``lensd``."""
    for problem, what in ((topic_problem(name), f"topic {name!r}"), (namespace_problem(namespace), f"namespace {namespace!r}"),
                          (node_problem(node), f"node name {node!r}")):
        if problem:
            raise RosError(f"{what} {problem}")
    ns = normalise_namespace(namespace)
    base = "" if ns == "/" else ns
    if name.startswith("/"):
        return name
    if name.startswith("~/"):
        return f"{base}/{node}/{name[2:]}"
    return f"{base}/{name}"


def dds_type_name(msgtype: str) -> str:
    """``geometry_msgs/msg/PoseWithCovarianceStamped`` -> ``geometry_msgs::msg::dds_::PoseWithCovarianceStamped_``."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg" or not all(parts):
        raise RosError(f"{msgtype!r} is not a message type name of the form pkg/msg/Name")
    return f"{parts[0]}::msg::dds_::{parts[2]}_"


def type_hash(distro: str, rihs01: str) -> str:
    """The type-hash key chunk rmw_zenoh uses on ``distro``: ``TypeHashNotSupported`` on
    Humble, the message's RIHS01 hash (``RIHS01_<64 hex>``) on Jazzy and Kilted."""
    if distro not in DISTROS:
        raise RosError(f"distro {distro!r}: must be one of {', '.join(DISTROS)}")
    if distro == "humble":
        return HUMBLE_TYPE_HASH
    if not re.fullmatch(r"RIHS01_[0-9a-f]{64}", rihs01):
        raise RosError(f"{rihs01!r} is not a RIHS01 type hash")
    return rihs01


def resolve_domain_id(configured: int, env: Mapping[str, str] | None = None) -> int:
    """``ros.domain_id`` if it is >= 0, else ``ROS_DOMAIN_ID`` from the environment, else 0."""
    if configured >= 0:
        return configured
    env = os.environ if env is None else env
    raw = env.get("ROS_DOMAIN_ID", "").strip()
    if not raw:
        return 0
    if not raw.isdigit() or int(raw) > MAX_DOMAIN_ID:
        raise RosError(f"ROS_DOMAIN_ID={raw!r}: must be an integer from 0 to {MAX_DOMAIN_ID} (or set ros.domain_id)")
    return int(raw)


def rmw_zenoh_key(domain_id: int, topic: str, msgtype: str, type_hash_chunk: str) -> str:
    """rmw_zenoh's data key for a fully qualified topic, e.g.
    ``0/bot1/lensd/pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/RIHS01_2643…``."""
    if not topic.startswith("/"):
        raise RosError(f"topic {topic!r} must be fully qualified (see resolve_topic)")
    return f"{int(domain_id)}/{topic.strip('/')}/{dds_type_name(msgtype)}/{type_hash_chunk}"


def bridge_key(topic: str, bridge_namespace: str = "") -> str:
    """zenoh-bridge-ros2dds's key for a fully qualified ROS name: the name without its leading
    ``/``, prefixed by the bridge's namespace (``/bot1`` + ``/lensd/pose`` -> ``bot1/lensd/pose``)."""
    if not topic.startswith("/"):
        raise RosError(f"topic {topic!r} must be fully qualified (see resolve_topic)")
    problem = namespace_problem(bridge_namespace)
    if problem:
        raise RosError(f"namespace {bridge_namespace!r} {problem}")
    ns = normalise_namespace(bridge_namespace).strip("/")
    name = topic.strip("/")
    return f"{ns}/{name}" if ns else name


# --- rmw_zenoh: attachment, QoS, liveliness -------------------------------------------------


def attachment(seq: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The attachment rmw_zenoh's subscribers require on every sample: zenoh-ext serialisation
    of (int64 sequence number, int64 source timestamp in ns, 16-byte GID as a sequence), i.e.
    8 bytes LE + 8 bytes LE + a one-byte length 0x10 + the 16 GID bytes = 33 bytes."""
    if len(gid) != 16:
        raise RosError(f"a GID is 16 bytes, got {len(gid)}")
    return struct.pack("<qqB16s", int(seq), int(source_timestamp_ns), 16, bytes(gid))


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp ns, GID) from a 33-byte attachment; RosError otherwise."""
    data = bytes(data)
    if len(data) != ATTACHMENT_BYTES or data[16] != 16:
        raise RosError(f"not an rmw_zenoh attachment ({len(data)} bytes, expected {ATTACHMENT_BYTES} with a 16-byte GID)")
    seq, ts, _n, gid = struct.unpack("<qqB16s", data)
    return seq, ts, gid


def qos_field(reliability: int = RELIABILITY_RELIABLE, durability: int = DURABILITY_VOLATILE,
              history: int = HISTORY_KEEP_LAST, depth: int = PUBLISHER_DEPTH) -> str:
    """The QoS chunk of a liveliness token, rmw_zenoh's format
    ``rel:dur:hist,depth:dl_s,dl_ns:ls_s,ls_ns:liv,liv_s,liv_ns`` with every value equal to
    rmw_zenoh's default left empty (deadline, lifespan and liveliness: always the defaults
    here). Keep-last 10, reliable, volatile: ``::,10:,:,:,,``."""
    d_rel, d_dur, d_hist, d_depth = RMW_ZENOH_DEFAULT_QOS

    def v(value: int, default: int) -> str:
        return "" if value == default else str(int(value))

    return f"{v(reliability, d_rel)}:{v(durability, d_dur)}:{v(history, d_hist)},{v(depth, d_depth)}:,:,:,,"


def mangle(name: str) -> str:
    """A ROS name as one key chunk of a liveliness token: every ``/`` becomes ``%``."""
    return name.replace("/", "%")


def node_token(domain_id: int, zid: str, nid: int, namespace: str, node: str, enclave: str = "/") -> str:
    """The node's liveliness token (``ros2 node list``):
    ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node>`` with ``/`` -> ``%``
    in each field (the root namespace is ``%``). A node's entity id is its node id."""
    return _token(domain_id, zid, nid, nid, "NN", enclave, namespace, node)


def publisher_token(domain_id: int, zid: str, nid: int, eid: int, namespace: str, node: str, topic: str,
                    msgtype: str, type_hash_chunk: str, qos: str | None = None, enclave: str = "/") -> str:
    """A publisher's liveliness token (``ros2 topic list``): the node's fields, then
    ``MP``, and ``/<topic>/<dds type>/<type hash>/<qos>`` (topic fully qualified, ``/`` -> ``%``)."""
    if not topic.startswith("/"):
        raise RosError(f"topic {topic!r} must be fully qualified (see resolve_topic)")
    return _token(domain_id, zid, nid, eid, "MP", enclave, namespace, node,
                  (mangle(topic), mangle(dds_type_name(msgtype)), mangle(type_hash_chunk), qos or qos_field()))


def subscriber_token(domain_id: int, zid: str, nid: int, eid: int, namespace: str, node: str, topic: str,
                     msgtype: str, type_hash_chunk: str, qos: str | None = None, enclave: str = "/") -> str:
    """A subscription's liveliness token (``ros2 topic info``): as :func:`publisher_token`, ``MS``."""
    if not topic.startswith("/"):
        raise RosError(f"topic {topic!r} must be fully qualified (see resolve_topic)")
    return _token(domain_id, zid, nid, eid, "MS", enclave, namespace, node,
                  (mangle(topic), mangle(dds_type_name(msgtype)), mangle(type_hash_chunk), qos or qos_field()))


def _token(domain_id: int, zid: str, nid: int, eid: int, kind: str, enclave: str, namespace: str, node: str,
           topic_fields: Sequence[str] = ()) -> str:
    if not re.fullmatch(r"[0-9a-f]{1,32}", zid):
        raise RosError(f"zid {zid!r} is not a zenoh session id (hex)")
    problem = namespace_problem(namespace) or node_problem(node)
    if problem:
        raise RosError(f"namespace {namespace!r} / node {node!r}: {problem}")
    fields = ["@ros2_lv", str(int(domain_id)), zid, str(int(nid)), str(int(eid)), kind,
              mangle(normalise_namespace(enclave)), mangle(normalise_namespace(namespace)), node, *topic_fields]
    if any(not f for f in fields):  # rmw_zenoh drops a token with an empty chunk
        raise RosError(f"empty field in liveliness token {fields!r}")
    return "/".join(fields)


def gid_for(token_key: str) -> bytes:
    """A publisher's 16-byte GID: a 128-bit hash of its liveliness key, as rmw_zenoh derives its
    own (it uses XXH3-128; any 16 bytes unique per publisher will do, and the key holds the
    session id, so this is unique per session and publisher)."""
    return hashlib.blake2b(token_key.encode(), digest_size=16).digest()


# --- time -------------------------------------------------------------------------------------


def ros_time(wall_ns: int) -> tuple[int, int]:
    """(sec, nanosec) of ``builtin_interfaces/Time`` for a wall-clock time in ns since the epoch."""
    wall_ns = int(wall_ns)
    if wall_ns < 0:
        raise RosError(f"time {wall_ns} ns is before the epoch")
    return wall_ns // 1_000_000_000, wall_ns % 1_000_000_000


def wall_ns_from_seconds(wall_s: float) -> int:
    """A wall-clock time in (float) seconds as integer ns, rounded, not truncated."""
    return int(round(float(wall_s) * 1e9))


# --- the pose: a small documented input -------------------------------------------------------

POSE_STATES = ("tracking", "initialising", "lost")


@dataclass(frozen=True)
class PoseInput:
    """What a PoseWithCovarianceStamped is built from, whatever the pose track's own layout.

    - ``state``: ``"tracking"``, ``"initialising"`` or ``"lost"`` (nothing is published when lost).
    - ``stamp_ns``: wall-clock time of the bin's end, ns since the epoch.
    - ``x``, ``y`` (m, map frame) with ``cov_xy`` (2x2, m², row-major 4 floats or 2x2), or None
      each where unknown.
    - ``heading`` (rad, counter-clockwise from the map's x axis: the route's direction at the
      pose) and ``heading_var`` (rad²), or None.
    - ``along`` (position along the route: metres where the map has positions, else place
      index) and ``along_var``, or None.

    Where the map has no positions (no x, y), the pose is given in a 1-D route frame: x =
    ``along``, y = 0, heading 0, var(x) = ``along_var``, var(y) = 0.
    """

    state: str
    stamp_ns: int
    x: float | None = None
    y: float | None = None
    cov_xy: Sequence[float] | None = None
    heading: float | None = None
    heading_var: float | None = None
    along: float | None = None
    along_var: float | None = None

    @classmethod
    def from_pose_body(cls, body: Mapping[str, Any], stamp_ns: int) -> PoseInput:
        """From a ``lensd.pose/1`` body (docs/protocol.md): ``status``, ``position``,
        ``covariance`` (the (x, y) block of its 2x2 or 4x4), ``place`` (along-route, in places);
        and, where the track adds them, ``heading``/``heading_var``, ``along`` and its
        variance (``along_var``, or the first entry of ``along_covariance``). Without ``heading``, the direction of ``velocity`` (when the
        robot moves) stands in for it."""
        pos = body.get("position")
        cov = body.get("covariance")
        cov_xy = None
        if cov is not None:
            c = [float(v) for v in cov]
            cov_xy = c[:2] + c[2:4] if len(c) == 4 else (c[0:2] + c[4:6] if len(c) == 16 else None)
        heading = body.get("heading")
        vel = body.get("velocity")
        if heading is None and vel is not None and math.hypot(float(vel[0]), float(vel[1])) > 1e-9:
            heading = math.atan2(float(vel[1]), float(vel[0]))
        along = body.get("along", body.get("place"))
        along_var = body.get("along_var")
        along_cov = body.get("along_covariance")  # (along, along velocity) 2x2, row-major
        if along_var is None and along_cov:
            along_var = along_cov[0]
        return cls(
            state=str(body.get("status", "lost")), stamp_ns=int(stamp_ns),
            x=None if pos is None else float(pos[0]), y=None if pos is None else float(pos[1]),
            cov_xy=cov_xy, heading=None if heading is None else float(heading),
            heading_var=_opt_float(body.get("heading_var")),
            along=_opt_float(along), along_var=_opt_float(along_var),
        )


def _opt_float(v: Any) -> float | None:
    return None if v is None else float(v)


def _finite(name: str, v: float) -> float:
    v = float(v)
    if not math.isfinite(v):
        raise RosError(f"pose {name} is not finite: {v}")
    return v


def pose_fields(p: PoseInput) -> dict[str, Any] | None:
    """Position, quaternion and the 6x6 covariance (row-major; x, y, z, rot x, rot y, rot z)
    of ``p``, or None when nothing is to be published (``lost``, or no position at all).

    z = 0 and roll = pitch = 0 on a planar map, so their variances are 0 (as amcl and other 2-D
    localisers write them); what lensd does not know gets :data:`UNKNOWN_VARIANCE`.
    """
    if p.state not in POSE_STATES:
        raise RosError(f"pose state {p.state!r}: must be one of {', '.join(POSE_STATES)}")
    if p.state == "lost":
        return None
    cov = [0.0] * 36
    if p.x is not None and p.y is not None:
        x, y = _finite("x", p.x), _finite("y", p.y)
        if p.cov_xy is not None:
            c = [_finite("covariance", v) for v in _flat(p.cov_xy)]
            if len(c) != 4:
                raise RosError(f"cov_xy needs 4 values (2x2), got {len(c)}")
            cov[0], cov[1], cov[6], cov[7] = c
        elif p.along_var is not None:  # only the along-route spread is known: take it both ways
            cov[0] = cov[7] = _finite("along_var", p.along_var)
        else:
            cov[0] = cov[7] = UNKNOWN_VARIANCE
        heading = p.heading
        cov[35] = UNKNOWN_VARIANCE if p.heading is None or p.heading_var is None else _finite("heading_var", p.heading_var)
    elif p.along is not None:  # a map without positions: a 1-D route frame
        x, y = _finite("along", p.along), 0.0
        cov[0] = UNKNOWN_VARIANCE if p.along_var is None else _finite("along_var", p.along_var)
        heading = 0.0
    else:
        return None
    yaw = 0.0 if heading is None else _finite("heading", heading)
    return {
        "position": (x, y, 0.0),
        "orientation": (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)),  # x, y, z, w
        "covariance": cov,
        "stamp": ros_time(p.stamp_ns),
    }


def _flat(values: Any) -> list[float]:
    out: list[float] = []
    for v in values:
        if isinstance(v, (list, tuple)) or (hasattr(v, "__len__") and not isinstance(v, (str, bytes))):
            out.extend(_flat(v))
        else:
            out.append(float(v))
    return out


# --- the place estimate: vision_msgs/msg/Classification ----------------------------------------
#
# Why Classification: it is the standard ROS 2 message for "scores over a set of classes
# with no pose", which is exactly a VPR answer (the places are the classes). A
# Detection2D/ObjectHypothesisWithPose would add an image box or a pose per hypothesis
# that a place estimate does not have (the pose is the pose topic's); std_msgs arrays
# would carry numbers without saying what they are. The map id rides in each class_id
# (``<map_id>/<place index>``), so an answer can never be read against the wrong map after
# a swap; header.stamp is the bin's end (wall clock), header.frame_id ros.frame_id.
# vision_msgs is not in ros-core; it is one apt package (ros-<distro>-vision-msgs), and
# a subscriber without it still sees the topic and its type name.


def place_class_id(map_id: str | None, place: int) -> str:
    """``<map_id>/<place index>`` (``none/<index>`` without a map id)."""
    return f"{map_id or 'none'}/{int(place)}"


def parse_class_id(class_id: str) -> tuple[str, int]:
    """(map id, place index) of a :func:`place_class_id`; RosError for anything else."""
    head, sep, tail = str(class_id).rpartition("/")
    if not sep or not head or not tail.isdigit():
        raise RosError(f"class_id {class_id!r} is not <map_id>/<place index>")
    return head, int(tail)


def place_hypotheses(body: Mapping[str, Any]) -> list[tuple[str, float]]:
    """The hypotheses of a ``lensd.place/1`` body, best first: its ``top_k`` places with their
    matcher scores (higher is better; the matcher's own units, not probabilities), or the
    one ``place``/``score`` when it has no top-k; empty while warming up or without an
    estimate (the message is still sent: the bin happened)."""
    if body.get("status") != "ok" or body.get("place") is None:
        return []
    map_id = body.get("map_id")
    top = [(int(i), float(sc)) for i, sc in (body.get("top_k") or ())]
    if not top:
        top = [(int(body["place"]), float(body.get("score") or 0.0))]
    return [(place_class_id(map_id, i), sc) for i, sc in top]


# --- /initialpose: what RViz's "2D Pose Estimate" sends -------------------------------------------


@dataclass(frozen=True)
class InitialPose:
    """A PoseWithCovarianceStamped reduced to the plane: ``x``, ``y`` (m, ``frame_id``),
    ``yaw`` (rad), ``cov_xy`` (2x2 row-major, m²), ``yaw_var`` (rad²), ``stamp_ns`` (ROS time)."""

    stamp_ns: int
    frame_id: str
    x: float
    y: float
    yaw: float
    cov_xy: tuple[float, float, float, float]
    yaw_var: float


def initial_pose(msg: Any) -> InitialPose:
    """From a decoded PoseWithCovarianceStamped; RosError when a value is not finite or the
    covariance's (x, y) block is not a covariance (negative variance)."""
    st = msg.header.stamp
    p = msg.pose.pose.position
    q = msg.pose.pose.orientation
    c = [float(v) for v in msg.pose.covariance]
    if len(c) != 36:
        raise RosError(f"covariance has {len(c)} entries, not 36")
    vals = [float(p.x), float(p.y), float(q.x), float(q.y), float(q.z), float(q.w), c[0], c[1], c[6], c[7], c[35]]
    if not all(math.isfinite(v) for v in vals):
        raise RosError("initial pose: a position, orientation or covariance value is not finite")
    if c[0] < 0 or c[7] < 0 or c[35] < 0:
        raise RosError("initial pose: negative variance in the covariance")
    yaw = math.atan2(2.0 * (float(q.w) * float(q.z) + float(q.x) * float(q.y)),
                     1.0 - 2.0 * (float(q.y) ** 2 + float(q.z) ** 2))
    return InitialPose(int(st.sec) * 1_000_000_000 + int(st.nanosec), str(msg.header.frame_id), float(p.x), float(p.y),
                       yaw, (c[0], c[1], c[6], c[7]), c[35])


# --- diagnostics from the status body ----------------------------------------------------------

LEVEL_OK, LEVEL_WARN, LEVEL_ERROR, LEVEL_STALE = 0, 1, 2, 3


def diagnostic_level(status: Mapping[str, Any], previous_errors: int | None = None) -> tuple[int, str]:
    """(level, message) of a ``lensd.status/1`` body: OK while running with a map; WARN while
    starting, reloading or stopping, or when errors were counted since the last report
    (``previous_errors``: the ``errors`` counter then); ERROR while running without a map or
    while the device is lost (``device.state`` "lost", or ``last_error`` "device lost: ...",
    until it is reopened)."""
    state = status.get("state")
    last = status.get("last_error") or ""
    errors = int((status.get("counters") or {}).get("errors", 0))
    if state == "running":
        if status.get("map") is None:
            return LEVEL_ERROR, "running without a map"
        if (status.get("device") or {}).get("state") == "lost" or last.startswith("device lost"):
            return LEVEL_ERROR, last or "device lost"
        if previous_errors is not None and errors > previous_errors:
            return LEVEL_WARN, f"{errors - previous_errors} new error(s): {last}" if last else f"{errors - previous_errors} new error(s)"
        return LEVEL_OK, "localising"
    if state in ("starting", "reloading", "stopping"):
        return LEVEL_WARN, str(state)
    return LEVEL_ERROR, f"unknown state {state!r}"


def diagnostic_values(status: Mapping[str, Any]) -> list[tuple[str, str]]:
    """The key/value pairs of the diagnostic status: state, map, device, bins, errors, rates;
    on an atlas also the segment in use (``atlas_id``, ``segment``, ``segments``,
    ``segment_first``, ``atlas_places``): a PoseWithCovarianceStamped has no field for it,
    and the pose itself is atlas-wide, continuous across a seam."""
    m = status.get("map") or {}
    dev = status.get("device") or {}
    c = status.get("counters") or {}
    r = status.get("rates") or {}
    pairs: list[tuple[str, Any]] = [
        ("state", status.get("state")),
        ("map_id", m.get("map_id", "")),
        ("map_places", m.get("places", "")),
        ("device_backend", dev.get("backend", "")),
        ("device_name", dev.get("name", "")),
        ("device_detail", dev.get("detail") or ""),
        *((name, c.get(name, "")) for name in ("bins", "estimates", "no_estimates", "maps_loaded", "maps_rejected", "errors")),
        ("bins_per_s", _fmt(r.get("bins_per_s"))),
        ("input_events_per_s", _fmt(r.get("input_events_per_s"))),
        ("last_error", status.get("last_error") or ""),
        ("uptime_s", _fmt(status.get("uptime_s"))),
        ("version", status.get("version", "")),
    ]
    if m.get("atlas_id") is not None:  # an atlas: which segment the chip holds (docs/ros2.md)
        pairs += [("atlas_id", m.get("atlas_id")), ("segment", m.get("segment")),
                  ("segments", m.get("segments")), ("segment_first", m.get("segment_first")),
                  ("atlas_places", m.get("atlas_places"))]
    return [(k, "" if v is None else str(v)) for k, v in pairs]


def _fmt(v: Any) -> str:
    return "" if v is None else f"{float(v):.3f}"


# --- CDR through rosbags -----------------------------------------------------------------------

_STORES = {"humble": "ROS2_HUMBLE", "jazzy": "ROS2_JAZZY", "kilted": "ROS2_KILTED"}


def load_typestore(distro: str) -> Any:
    """rosbags' type store for ``distro`` (message classes, CDR, RIHS01 hashes).
    Raises MissingPackageError when rosbags is not installed."""
    if distro not in _STORES:
        raise RosError(f"distro {distro!r}: must be one of {', '.join(DISTROS)}")
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise missing_package("the ROS 2 output", "rosbags", "ros") from None
    store = getattr(Stores, _STORES[distro], None)
    if store is None:  # an older rosbags without this distro's store
        raise missing_package(f"the ROS 2 output for {distro}", "rosbags>=0.10", "ros",
                              hint="this rosbags has no store for it")
    ts = get_typestore(store)
    register_vision_msgs(ts)
    return ts


def register_vision_msgs(ts: Any) -> None:
    """Add the two vision_msgs types of the place topic to a rosbags type store (idempotent)."""
    if PLACE_TYPE in ts.types:
        return
    from rosbags.typesys import get_types_from_msg

    types: dict[str, Any] = {}
    for name, text in VISION_MSGS_DEFINITIONS.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)


class Codec:
    """Builds, serialises and parses the two messages with one rosbags type store."""

    def __init__(self, typestore: Any, distro: str) -> None:
        self.ts = typestore
        self.distro = distro
        t = typestore.types
        self._Time = t["builtin_interfaces/msg/Time"]
        self._Header = t["std_msgs/msg/Header"]
        self._Point = t["geometry_msgs/msg/Point"]
        self._Quaternion = t["geometry_msgs/msg/Quaternion"]
        self._Pose = t["geometry_msgs/msg/Pose"]
        self._PoseWithCovariance = t["geometry_msgs/msg/PoseWithCovariance"]
        self._PoseWCS = t[POSE_TYPE]
        self._KeyValue = t["diagnostic_msgs/msg/KeyValue"]
        self._DiagnosticStatus = t["diagnostic_msgs/msg/DiagnosticStatus"]
        self._DiagnosticArray = t[DIAGNOSTICS_TYPE]
        register_vision_msgs(typestore)
        self._Hypothesis = t["vision_msgs/msg/ObjectHypothesis"]
        self._Classification = t[PLACE_TYPE]

    def rihs01(self, msgtype: str) -> str:
        return str(self.ts.hash_rihs01(msgtype))

    def type_hash(self, msgtype: str) -> str:
        """The key chunk for ``msgtype`` on this codec's distro."""
        return type_hash(self.distro, "" if self.distro == "humble" else self.rihs01(msgtype))

    def _header(self, stamp: tuple[int, int], frame_id: str) -> Any:
        return self._Header(stamp=self._Time(sec=int(stamp[0]), nanosec=int(stamp[1])), frame_id=frame_id)

    def pose_cdr(self, fields: Mapping[str, Any], frame_id: str) -> bytes:
        """CDR (with its 4-byte header) of a PoseWithCovarianceStamped from :func:`pose_fields`."""
        import numpy as np

        px, py, pz = fields["position"]
        qx, qy, qz, qw = fields["orientation"]
        msg = self._PoseWCS(
            header=self._header(fields["stamp"], frame_id),
            pose=self._PoseWithCovariance(
                pose=self._Pose(position=self._Point(x=px, y=py, z=pz),
                                orientation=self._Quaternion(x=qx, y=qy, z=qz, w=qw)),
                covariance=np.asarray(fields["covariance"], dtype=np.float64),
            ),
        )
        return bytes(self.ts.serialize_cdr(msg, POSE_TYPE, little_endian=True))

    def diagnostics_cdr(self, stamp: tuple[int, int], level: int, name: str, message: str, hardware_id: str,
                        values: Sequence[tuple[str, str]], frame_id: str = "") -> bytes:
        """CDR of a DiagnosticArray holding one DiagnosticStatus."""
        st = self._DiagnosticStatus(level=int(level), name=name, message=message, hardware_id=hardware_id,
                                    values=[self._KeyValue(key=k, value=v) for k, v in values])
        msg = self._DiagnosticArray(header=self._header(stamp, frame_id), status=[st])
        return bytes(self.ts.serialize_cdr(msg, DIAGNOSTICS_TYPE, little_endian=True))

    def place_cdr(self, stamp: tuple[int, int], frame_id: str, hypotheses: Sequence[tuple[str, float]]) -> bytes:
        """CDR of a vision_msgs/Classification: one ObjectHypothesis per (class_id, score)."""
        msg = self._Classification(header=self._header(stamp, frame_id),
                                   results=[self._Hypothesis(class_id=c, score=float(sc)) for c, sc in hypotheses])
        return bytes(self.ts.serialize_cdr(msg, PLACE_TYPE, little_endian=True))

    def decode(self, data: bytes, msgtype: str) -> Any:
        """The rosbags message object in ``data`` (CDR with header); RosError if it is not one."""
        try:
            return self.ts.deserialize_cdr(bytes(data), msgtype)
        except Exception as exc:  # rosbags raises several unrelated types on bad bytes
            raise RosError(f"not a {msgtype} in CDR: {type(exc).__name__}: {exc}") from None


def message_to_dict(msg: Any) -> Any:
    """A rosbags message as plain data (for ``lensd ros-echo --json``)."""
    import numpy as np

    if hasattr(msg, "__dataclass_fields__"):
        return {k: message_to_dict(getattr(msg, k)) for k in msg.__dataclass_fields__ if k != "__msgtype__"}
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    if isinstance(msg, (list, tuple)):
        return [message_to_dict(v) for v in msg]
    return msg


# --- the plan: every key and token one configuration gives -----------------------------------


@dataclass(frozen=True)
class Endpoint:
    """One ROS publication: its ROS name, type, zenoh key and (rmw_zenoh) liveliness token."""

    topic: str
    msgtype: str
    key: str
    token: str | None
    gid: bytes | None


@dataclass(frozen=True)
class Plan:
    """Everything a ROS configuration means on the wire, computed without a network.
    ``place`` (a publication) and ``initialpose`` (a subscription) are None when their
    topic is configured empty."""

    flavour: str
    distro: str
    domain_id: int | None
    namespace: str
    node: str
    pose: Endpoint
    diagnostics: Endpoint
    node_token: str | None
    place: Endpoint | None = None
    initialpose: Endpoint | None = None

    def subscription_key(self, ep: Endpoint) -> str:
        """The key expression to subscribe to ``ep`` with: rmw_zenoh under any type hash (so
        a publisher of another distro is heard and can be reported), the bridge's key as is."""
        return ep.key.rsplit("/", 1)[0] + "/*" if self.flavour == "rmw_zenoh" else ep.key


PUBLICATIONS = (("topic", POSE_TYPE, "lensd/pose"), ("diagnostics_topic", DIAGNOSTICS_TYPE, "/diagnostics"),
                ("place_topic", PLACE_TYPE, "lensd/place"))
"""(config field, type, default topic) of each publication; entity ids 1, 2, 3 in this order."""
SUBSCRIPTION = ("initialpose_topic", INITIALPOSE_TYPE, "initialpose")
"""The one subscription (entity id 4)."""


def plan(cfg: Any, codec: Codec, zid: str, env: Mapping[str, str] | None = None) -> Plan:
    """The keys and tokens for a :class:`lensd.config.RosConfig` and a zenoh session id.

    rmw_zenoh: the topic resolves under ``cfg.namespace``; node id 0, publisher entity ids
    1 (pose), 2 (diagnostics), 3 (place), subscription 4 (initialpose). bridge:
    ``cfg.namespace`` is the bridge's namespace and prefixes every key; topics resolve from
    the root.
    """
    if cfg.flavour not in FLAVOURS:
        raise RosError(f"flavour {cfg.flavour!r}: must be one of {', '.join(FLAVOURS)}")
    ns = normalise_namespace(cfg.namespace)
    node = cfg.node_name
    wanted = [(eid, getattr(cfg, f, default), t) for eid, (f, t, default) in enumerate((*PUBLICATIONS, SUBSCRIPTION), start=1)]
    eps: list[Endpoint | None] = []
    if cfg.flavour == "bridge":
        for _eid, topic, msgtype in wanted:
            if not topic:
                eps.append(None)
                continue
            full = resolve_topic(topic, "/", node)
            eps.append(Endpoint(full, msgtype, bridge_key(full, ns), None, None))
        return Plan("bridge", codec.distro, None, ns, node, eps[0], eps[1], None, eps[2], eps[3])  # type: ignore[arg-type]
    domain = resolve_domain_id(cfg.domain_id, env)
    for eid, topic, msgtype in wanted:
        if not topic:
            eps.append(None)
            continue
        full = resolve_topic(topic, ns, node)
        th = codec.type_hash(msgtype)
        make = subscriber_token if eid == 4 else publisher_token
        tok = make(domain, zid, 0, eid, ns, node, full, msgtype, th)
        eps.append(Endpoint(full, msgtype, rmw_zenoh_key(domain, full, msgtype, th), tok, gid_for(tok)))
    if eps[0] is None or eps[1] is None:
        raise RosError("the pose and diagnostics topics must be set")
    return Plan("rmw_zenoh", codec.distro, domain, ns, node, eps[0], eps[1], node_token(domain, zid, 0, ns, node),
                eps[2], eps[3])


# --- the publisher -------------------------------------------------------------------------------


class RosPublisher:
    """Publishes lensd's pose and health as ROS 2 messages on an open zenoh session.

    ``bus`` is a :class:`lensd.bus.session.Bus` (its session is used, and this publisher is undeclared
    when the bus closes) or a bare ``zenoh.Session``. Thread-safe; a network failure is logged
    and counted, never raised (localisation must not stop because nobody hears it).
    """

    def __init__(self, bus: Any, cfg: Any, robot_id: str, *, codec: Codec | None = None,
                 env: Mapping[str, str] | None = None, clock_ns: Callable[[], int] = time.time_ns) -> None:
        import zenoh

        self._zenoh = zenoh
        self.cfg = cfg
        self.robot_id = robot_id
        self.codec = codec or Codec(load_typestore(cfg.distro), cfg.distro)
        session = getattr(bus, "session", bus)
        self._session = session
        self.zid = str(session.zid())
        self.plan = plan(cfg, self.codec, self.zid, env)
        self._clock_ns = clock_ns
        self._lock = threading.Lock()
        self._seq = {"pose": 0, "diagnostics": 0, "place": 0}
        self.counters = {"pose": 0, "pose_skipped": 0, "diagnostics": 0, "place": 0, "errors": 0,
                         "initialpose": 0, "initialpose_bad": 0}
        self._prev_errors: int | None = None
        self._entities: list[Any] = []
        self._pub_place = None
        try:
            for ep in (self.plan.pose, self.plan.diagnostics):
                self._entities.append(session.declare_publisher(
                    ep.key, congestion_control=zenoh.CongestionControl.DROP))
            self._pub_pose, self._pub_diag = self._entities
            if self.plan.place is not None:
                self._pub_place = session.declare_publisher(self.plan.place.key,
                                                            congestion_control=zenoh.CongestionControl.DROP)
                self._entities.append(self._pub_place)
            if self.plan.node_token is not None:
                for key in (self.plan.node_token, self.plan.pose.token, self.plan.diagnostics.token,
                            self.plan.place.token if self.plan.place is not None else None):
                    if key is not None:
                        self._entities.append(session.liveliness().declare_token(key))
        except BaseException:
            self.undeclare()
            raise
        track = getattr(bus, "_track", None)
        if callable(track):
            track(self)

    # -- state -----------------------------------------------------------------------------

    def describe(self) -> dict[str, Any]:
        """For the status message: what is published where."""
        p = self.plan
        return {"enabled": True, "flavour": p.flavour, "distro": p.distro, "domain_id": p.domain_id,
                "pose_topic": p.pose.topic, "pose_key": p.pose.key, "diagnostics_topic": p.diagnostics.topic,
                "diagnostics_key": p.diagnostics.key,
                "place_topic": p.place.topic if p.place else None, "place_key": p.place.key if p.place else None,
                "initialpose_topic": p.initialpose.topic if p.initialpose else None,
                "reason": None, **self.counters}

    # -- publishing ----------------------------------------------------------------------------

    def _put(self, which: str, pub: Any, ep: Endpoint, payload: bytes) -> bool:
        with self._lock:
            self._seq[which] += 1
            seq = self._seq[which]
        kwargs: dict[str, Any] = {}
        if ep.gid is not None:
            kwargs["attachment"] = attachment(seq, self._clock_ns(), ep.gid)
        try:
            pub.put(payload, **kwargs)
        except self._zenoh.ZError as exc:
            self.counters["errors"] += 1
            import structlog

            structlog.get_logger("lensd.ros").warning("ROS publish failed", key=ep.key, error=str(exc))
            return False
        self.counters[which] += 1
        return True

    def publish_pose(self, pose: PoseInput) -> bool:
        """Publish one PoseWithCovarianceStamped; False (nothing sent) while the track is lost."""
        fields = pose_fields(pose)
        if fields is None:
            self.counters["pose_skipped"] += 1
            return False
        return self._put("pose", self._pub_pose, self.plan.pose, self.codec.pose_cdr(fields, self.cfg.frame_id))

    def publish_place(self, body: Mapping[str, Any], stamp_ns: int) -> bool:
        """Publish one vision_msgs/Classification for a ``lensd.place/1`` body (its top-k as
        hypotheses, :func:`place_hypotheses`), stamped ``stamp_ns``; False without a place topic."""
        if self._pub_place is None or self.plan.place is None:
            return False
        data = self.codec.place_cdr(ros_time(stamp_ns), self.cfg.frame_id, place_hypotheses(body))
        return self._put("place", self._pub_place, self.plan.place, data)

    def subscribe_initialpose(self, on_pose: Callable[[InitialPose], None],
                              on_bad: Callable[[str, str], None] | None = None) -> bool:
        """Listen on the initial-pose topic (rmw_zenoh: under any type hash, with a
        subscription liveliness token). ``on_pose(InitialPose)`` is called on zenoh's thread
        for each decodable message; ``on_bad(key, reason)`` for the others (counted). False
        when no initial-pose topic is configured."""
        ep = self.plan.initialpose
        if ep is None:
            return False

        def handler(sample: Any) -> None:
            key = str(sample.key_expr)
            try:
                msg = self.codec.decode(sample.payload.to_bytes(), ep.msgtype)
                pose = initial_pose(msg)
            except (RosError, AttributeError, TypeError, ValueError) as exc:
                self.counters["initialpose_bad"] += 1
                if on_bad is not None:
                    on_bad(key, str(exc))
                return
            self.counters["initialpose"] += 1
            on_pose(pose)

        self._entities.append(self._session.declare_subscriber(self.plan.subscription_key(ep), handler))
        if ep.token is not None:
            self._entities.append(self._session.liveliness().declare_token(ep.token))
        return True

    def publish_diagnostics(self, status: Mapping[str, Any], stamp_ns: int | None = None,
                            note: tuple[int, str] | None = None) -> bool:
        """Publish the DiagnosticArray for a ``lensd.status/1`` body (stamped now by default).
        ``note`` (level, message) replaces the level and message the status gives (an
        initial pose refused, sent at once rather than at the next status period)."""
        level, message = diagnostic_level(status, self._prev_errors) if note is None else note
        if note is None:
            self._prev_errors = int((status.get("counters") or {}).get("errors", 0))
        dev = status.get("device") or {}
        hardware_id = f"{self.robot_id}/{dev.get('backend', 'none')}:{dev.get('name', '')}"
        data = self.codec.diagnostics_cdr(
            ros_time(self._clock_ns() if stamp_ns is None else stamp_ns), level,
            f"{self.plan.node}: place recognition ({self.robot_id})", message, hardware_id, diagnostic_values(status))
        return self._put("diagnostics", self._pub_diag, self.plan.diagnostics, data)

    # -- lifecycle ------------------------------------------------------------------------------

    def undeclare(self) -> None:
        """Withdraw the tokens and publishers (idempotent)."""
        with self._lock:
            ents, self._entities = self._entities, []
        for ent in reversed(ents):
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001 - closing must get to the end
                pass

    close = undeclare


def status_text(entry: Mapping[str, Any]) -> str:
    """The ``ros`` entry of a status message in one line (``lensd status``)."""
    if not entry.get("enabled"):
        return f"off: {entry['reason']}" if entry.get("reason") else "off"
    where = f"domain {entry.get('domain_id')}, " if entry.get("domain_id") is not None else ""
    pose = (f"{entry.get('pose_topic')} {entry.get('pose', 0)} sent, {entry.get('pose_skipped', 0)} skipped (lost)"
            if entry.get("pose_source", True) else f"{entry.get('pose_topic')} none (no pose track)")
    place = f"; place {entry['place_topic']} {entry.get('place', 0)} sent" if entry.get("place_topic") else ""
    init = (f"; {entry['initialpose_topic']} {entry.get('initialpose', 0)} received"
            + (f", {entry['initialpose_refused']} refused" if entry.get("initialpose_refused") else "")
            if entry.get("initialpose_topic") else "")
    return (f"{entry.get('flavour')} {entry.get('distro')}, {where}pose {pose}; "
            f"{entry.get('diagnostics_topic')} {entry.get('diagnostics', 0)} sent{place}{init}; errors {entry.get('errors', 0)}")


def disabled_status(reason: str | None) -> dict[str, Any]:
    """The ``ros`` entry of the status message when the ROS output is off (and why)."""
    return {"enabled": False, "reason": reason}


def open_output(bus: Any, cfg: Any, robot_id: str, *, loader: Callable[[str], Any] = load_typestore,
                env: Mapping[str, str] | None = None) -> tuple[RosPublisher | None, dict[str, Any]]:
    """The daemon's one call: (publisher or None, the status entry). ``cfg`` is the ``[ros]``
    section. Off by configuration: (None, enabled False, reason None). Without rosbags, or with
    a ROS_DOMAIN_ID that is not a domain: (None, enabled False, the reason) and one log line;
    the daemon runs on without ROS output. ``loader`` is handed in by tests to stand for a
    missing package."""
    if not cfg.enabled:
        return None, disabled_status(None)
    import structlog

    log = structlog.get_logger("lensd.ros")
    from lensd.errors import MissingPackageError

    try:
        codec = Codec(loader(cfg.distro), cfg.distro)
        pub = RosPublisher(bus, cfg, robot_id, codec=codec, env=env)
    except (MissingPackageError, RosError) as exc:
        reason = str(exc)
        log.warning("ROS 2 output off", reason=reason)
        return None, disabled_status(reason)
    p = pub.plan
    log.info("ROS 2 output on", flavour=p.flavour, distro=p.distro, domain_id=p.domain_id,
             pose=p.pose.topic, pose_key=p.pose.key, diagnostics_key=p.diagnostics.key)
    return pub, pub.describe()
