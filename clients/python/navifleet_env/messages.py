"""The environment protocol's messages (kinds 0x0601-0x0605), field for field as
``protocol/src/messages/environment.rs`` defines them, with the same validation rules.

Every message is a dataclass; :func:`encode` puts one in its envelope (validating it first, as
the Rust sender does) and :func:`decode` reads one (checking the envelope, the body and the
validation rules, as the Rust reader does).
"""

import math
from dataclasses import dataclass, field
from typing import List, Optional, Tuple

from . import codec
from .codec import DecodeError, Reader, Writer

MAX_ENV_IMAGE_SIDE = 4096
MAX_ENV_MAP_NODES = 1024
MAX_ENV_INFO = 32
MAX_ENV_INFO_KEY = 64
MAX_NAME_LEN = 256
MAX_ENV_MESSAGE = 1024

# Enum variants, by index (declaration order in Rust).
RGB8, JPEG = 0, 1
IMAGE_ENCODINGS = ("rgb8", "jpeg")
VELOCITY, WAYPOINT = 0, 1
ACTION_KINDS = ("velocity", "waypoint")
TERMINATIONS = ("goal_reached", "timeout", "stuck", "cancelled", "failed")
ERROR_KINDS = ("BadRequest", "NotRunning", "BadTask", "Failed")
BAD_REQUEST, NOT_RUNNING, BAD_TASK, FAILED = range(4)


class InvalidMessage(DecodeError):
    """A message that decodes but breaks a rule of its kind (``field`` names the field)."""

    def __init__(self, kind, field_name, reason):
        super().__init__(f"invalid {kind} message: field `{field_name}` {reason}")
        self.field = field_name


@dataclass
class EnvTask:
    scene: str
    world_seed: int
    task: str
    seed: int


@dataclass
class EnvReset:
    episode: int
    task: EnvTask

    KIND = 0x0601


@dataclass
class EnvImage:
    encoding: int  # RGB8 or JPEG
    width: int
    height: int
    data: bytes


@dataclass
class EnvPose:
    x: float
    y: float
    yaw: float


@dataclass
class EnvObservation:
    image: EnvImage
    pose: EnvPose
    time_s: float


@dataclass
class EnvMapNode:
    image: EnvImage
    position: Optional[Tuple[float, float]] = None


@dataclass
class EnvInfoEntry:
    key: str
    value: str


@dataclass
class EnvStarted:
    episode: int
    map_id: str
    world_id: str
    action: int  # VELOCITY or WAYPOINT
    control_rate_hz: float
    max_v: float
    max_w: float
    map: List[EnvMapNode]
    goal_node: int
    goal_position: Optional[Tuple[float, float]]
    observation: EnvObservation
    info: List[EnvInfoEntry] = field(default_factory=list)

    KIND = 0x0602


@dataclass
class EnvAction:
    kind: int  # VELOCITY (a, b) = (v, w) or WAYPOINT (a, b) = (x, y)
    a: float
    b: float


@dataclass
class EnvAct:
    episode: int
    step: int
    action: EnvAction

    KIND = 0x0603


@dataclass
class EnvStep:
    episode: int
    step: int
    observation: EnvObservation
    collided: bool
    success: bool
    done: Optional[int]  # index into TERMINATIONS
    info: List[EnvInfoEntry] = field(default_factory=list)

    KIND = 0x0604


@dataclass
class EnvRefusal:
    episode: int
    kind: int  # index into ERROR_KINDS
    message: str

    KIND = 0x0605


LIMITS = {
    EnvReset.KIND: codec.CONTROL_LIMIT,
    EnvStarted.KIND: codec.BULK_LIMIT,
    EnvAct.KIND: codec.CONTROL_LIMIT,
    EnvStep.KIND: codec.DOCUMENT_LIMIT,
    EnvRefusal.KIND: codec.CONTROL_LIMIT,
}
NAMES = {EnvReset.KIND: "EnvReset", EnvStarted.KIND: "EnvStarted", EnvAct.KIND: "EnvAct",
         EnvStep.KIND: "EnvStep", EnvRefusal.KIND: "EnvRefusal"}

# ---- writing -------------------------------------------------------------------------------


def _w_image(w, im):
    w.u32(im.encoding)
    w.u32(im.width)
    w.u32(im.height)
    w.bytes(im.data)


def _w_pair(w, p):
    w.f64(p[0])
    w.f64(p[1])


def _w_observation(w, o):
    _w_image(w, o.image)
    w.f64(o.pose.x)
    w.f64(o.pose.y)
    w.f64(o.pose.yaw)
    w.f64(o.time_s)


def _w_info(w, info):
    def entry(e):
        w.str(e.key)
        w.str(e.value)
    w.seq(info, entry)


def _body(msg):
    w = Writer()
    if isinstance(msg, EnvReset):
        w.u64(msg.episode)
        w.str(msg.task.scene)
        w.u64(msg.task.world_seed)
        w.str(msg.task.task)
        w.u64(msg.task.seed)
    elif isinstance(msg, EnvStarted):
        w.u64(msg.episode)
        w.str(msg.map_id)
        w.str(msg.world_id)
        w.u32(msg.action)
        w.f64(msg.control_rate_hz)
        w.f64(msg.max_v)
        w.f64(msg.max_w)

        def node(n):
            _w_image(w, n.image)
            w.option(n.position, lambda p: _w_pair(w, p))
        w.seq(msg.map, node)
        w.u32(msg.goal_node)
        w.option(msg.goal_position, lambda p: _w_pair(w, p))
        _w_observation(w, msg.observation)
        _w_info(w, msg.info)
    elif isinstance(msg, EnvAct):
        w.u64(msg.episode)
        w.u32(msg.step)
        w.u32(msg.action.kind)
        w.f64(msg.action.a)
        w.f64(msg.action.b)
    elif isinstance(msg, EnvStep):
        w.u64(msg.episode)
        w.u32(msg.step)
        _w_observation(w, msg.observation)
        w.bool(msg.collided)
        w.bool(msg.success)
        w.option(msg.done, w.u32)
        _w_info(w, msg.info)
    elif isinstance(msg, EnvRefusal):
        w.u64(msg.episode)
        w.u32(msg.kind)
        w.str(msg.message)
    else:
        raise TypeError(f"not an environment message: {type(msg).__name__}")
    return bytes(w.buf)


def encode(msg):
    """``msg`` in its envelope; refuses (``InvalidMessage``) what a Rust reader would refuse."""
    validate(msg)
    return codec.envelope(msg.KIND, _body(msg), LIMITS[msg.KIND])

# ---- reading -------------------------------------------------------------------------------


def _r_image(r):
    return EnvImage(encoding=r.variant(2), width=r.u32(), height=r.u32(), data=r.bytes())


def _r_pair(r):
    return (r.f64(), r.f64())


def _r_observation(r):
    image = _r_image(r)
    pose = EnvPose(r.f64(), r.f64(), r.f64())
    return EnvObservation(image=image, pose=pose, time_s=r.f64())


def _r_info(r):
    return r.seq(lambda: EnvInfoEntry(r.str(), r.str()), MAX_ENV_INFO * 16)


def _read(kind, r):
    if kind == EnvReset.KIND:
        episode = r.u64()
        return EnvReset(episode, EnvTask(scene=r.str(), world_seed=r.u64(), task=r.str(), seed=r.u64()))
    if kind == EnvStarted.KIND:
        episode, map_id, world_id, action = r.u64(), r.str(), r.str(), r.variant(2)
        rate, max_v, max_w = r.f64(), r.f64(), r.f64()
        nodes = r.seq(lambda: EnvMapNode(_r_image(r), r.option(lambda: _r_pair(r))), MAX_ENV_MAP_NODES * 4)
        goal_node = r.u32()
        goal_position = r.option(lambda: _r_pair(r))
        return EnvStarted(episode, map_id, world_id, action, rate, max_v, max_w, nodes, goal_node, goal_position,
                          _r_observation(r), _r_info(r))
    if kind == EnvAct.KIND:
        episode, step = r.u64(), r.u32()
        return EnvAct(episode, step, EnvAction(r.variant(2), r.f64(), r.f64()))
    if kind == EnvStep.KIND:
        episode, step, obs = r.u64(), r.u32(), _r_observation(r)
        collided, success = r.bool(), r.bool()
        done = r.option(lambda: r.variant(len(TERMINATIONS)))
        return EnvStep(episode, step, obs, collided, success, done, _r_info(r))
    if kind == EnvRefusal.KIND:
        return EnvRefusal(r.u64(), r.variant(len(ERROR_KINDS)), r.str())
    raise DecodeError(f"unknown message kind 0x{kind:04x}")


def peek_kind(data):
    """The kind code of an envelope, after the header checks."""
    return codec.peek_header(data, LIMITS)[0]


def decode(data, expect=None):
    """The message in envelope ``data`` (of class ``expect``, when given)."""
    kind, body = codec.peek_header(data, LIMITS)
    if expect is not None and kind != expect.KIND:
        raise DecodeError(f"expected a {NAMES[expect.KIND]} message, got {NAMES[kind]}")
    r = Reader(body)
    msg = _read(kind, r)
    r.done()
    validate(msg)
    return msg

# ---- validation (the Rust `Validate` impls) --------------------------------------------------


def _check_len(kind, name, text, most):
    n = len(text.encode("utf-8"))
    if n > most:
        raise InvalidMessage(kind, name, f"is {n} bytes, at most {most} allowed")


def _finite(kind, name, values):
    if not all(math.isfinite(v) for v in values):
        raise InvalidMessage(kind, name, "must be finite")


def check_image(kind, name, im):
    if not (1 <= im.width <= MAX_ENV_IMAGE_SIDE and 1 <= im.height <= MAX_ENV_IMAGE_SIDE):
        raise InvalidMessage(kind, name, f"is {im.width}x{im.height}, each side must be 1..={MAX_ENV_IMAGE_SIDE}")
    raw = im.width * im.height * 3
    if im.encoding == RGB8 and len(im.data) != raw:
        raise InvalidMessage(kind, f"{name}.data", f"has {len(im.data)} bytes, {im.width}x{im.height} RGB8 is {raw}")
    if im.encoding == JPEG and im.data[:3] != b"\xff\xd8\xff":
        raise InvalidMessage(kind, f"{name}.data", "is not a JPEG (no start-of-image marker)")


def _check_observation(kind, o):
    check_image(kind, "observation.image", o.image)
    _finite(kind, "observation.pose", (o.pose.x, o.pose.y, o.pose.yaw))
    if not (math.isfinite(o.time_s) and o.time_s >= 0):
        raise InvalidMessage(kind, "observation.time_s", "must be finite and non-negative")


def _check_info(kind, info):
    if len(info) > MAX_ENV_INFO:
        raise InvalidMessage(kind, "info", f"has {len(info)} entries, at most {MAX_ENV_INFO}")
    for i, e in enumerate(info):
        if not e.key:
            raise InvalidMessage(kind, f"info[{i}].key", "is empty")
        _check_len(kind, f"info[{i}].key", e.key, MAX_ENV_INFO_KEY)
        _check_len(kind, f"info[{i}].value", e.value, MAX_NAME_LEN)


def validate(msg):
    """Raises :class:`InvalidMessage` where the Rust side would refuse ``msg``."""
    name = NAMES.get(getattr(msg, "KIND", None), type(msg).__name__)
    if isinstance(msg, EnvReset):
        if msg.episode == 0:
            raise InvalidMessage(name, "episode", "must be non-zero")
        _check_len(name, "task.scene", msg.task.scene, MAX_NAME_LEN)
        _check_len(name, "task.task", msg.task.task, MAX_NAME_LEN)
    elif isinstance(msg, EnvStarted):
        _check_len(name, "map_id", msg.map_id, MAX_NAME_LEN)
        _check_len(name, "world_id", msg.world_id, MAX_NAME_LEN)
        for fname in ("control_rate_hz", "max_v", "max_w"):
            v = getattr(msg, fname)
            if not (math.isfinite(v) and v > 0):
                raise InvalidMessage(name, fname, f"is {v}, must be finite and positive")
        if not 1 <= len(msg.map) <= MAX_ENV_MAP_NODES:
            raise InvalidMessage(name, "map", f"has {len(msg.map)} nodes, must be 1..={MAX_ENV_MAP_NODES}")
        w, h = msg.map[0].image.width, msg.map[0].image.height
        for i, node in enumerate(msg.map):
            check_image(name, f"map[{i}].image", node.image)
            if (node.image.width, node.image.height) != (w, h):
                raise InvalidMessage(name, f"map[{i}].image",
                                     f"is {node.image.width}x{node.image.height}, node 0 is {w}x{h}")
            _finite(name, f"map[{i}].position", node.position or (0.0, 0.0))
        if msg.goal_node >= len(msg.map):
            raise InvalidMessage(name, "goal_node", f"{msg.goal_node} is past the map's {len(msg.map)} nodes")
        _finite(name, "goal_position", msg.goal_position or (0.0, 0.0))
        _check_observation(name, msg.observation)
        _check_info(name, msg.info)
    elif isinstance(msg, EnvAct):
        if msg.episode == 0:
            raise InvalidMessage(name, "episode", "must be non-zero")
        if msg.step == 0:
            raise InvalidMessage(name, "step", "counts from 1")
        _finite(name, "action", (msg.action.a, msg.action.b))
    elif isinstance(msg, EnvStep):
        _check_observation(name, msg.observation)
        _check_info(name, msg.info)
    elif isinstance(msg, EnvRefusal):
        _check_len(name, "message", msg.message, MAX_ENV_MESSAGE)
    else:
        raise TypeError(f"not an environment message: {type(msg).__name__}")
