"""rmw_zenoh's parser of liveliness tokens, line for line in Python, for the tests.

ros2/rmw_zenoh, rmw_zenoh_cpp/src/detail/liveliness_utils.cpp: `Entity::make(const
std::string & keyexpr)` splits the token on ``/`` (`split_keyexpr`), wants at least the
parts up to the node name, none of them empty, the admin space ``@ros2_lv`` and a known
entity kind; a publisher / subscription / service token must have every part up to the QoS,
which `keyexpr_to_qos` parses: six ``:``-separated parts; the history part ``history,depth``,
deadline and lifespan ``sec,nsec``, liveliness ``kind,sec,nsec`` (at least that many
``,``-separated fields each); reliability, durability, history and liveliness either empty
(rmw_zenoh's default, rmw_zenoh_cpp/src/detail/qos.cpp) or one of the enum values its maps
hold (``str_to_qos_*``); the numbers empty or digits only (`str_to_size_t`'s strtoul with
nothing left over). Any failure: the token is refused ("invalid qos keyexpr" for the QoS).
docs/design.md ("Graph Cache") describes the layout. The enum values are rmw's (rmw/types.h).
"""

from __future__ import annotations

from dataclasses import dataclass

ADMIN_SPACE = "@ros2_lv"
ENTITIES = ("NN", "MP", "MS", "SS", "SC")
# Indices of the parts (KeyexprIndex): ... NodeName = 8, ..., TopicQoS = 12.
NODE_NAME, TOPIC_QOS = 8, 12
# rmw/types.h: SYSTEM_DEFAULT 0, then the policies; UNKNOWN 3 (history, reliability,
# durability) / 4 (liveliness: AUTOMATIC 1, MANUAL_BY_NODE deprecated 2, MANUAL_BY_TOPIC 3).
RELIABILITY = {"0": "system_default", "1": "reliable", "2": "best_effort", "3": "unknown"}
DURABILITY = {"0": "system_default", "1": "transient_local", "2": "volatile", "3": "unknown"}
HISTORY = {"0": "system_default", "1": "keep_last", "2": "keep_all", "3": "unknown"}
LIVELINESS = {"0": "system_default", "1": "automatic", "3": "manual_by_topic", "4": "unknown",
              "5": "best_available"}  # fmt: skip
DEFAULTS = {"reliability": "reliable", "durability": "volatile", "history": "keep_last",
            "depth": 42, "liveliness": "automatic"}  # fmt: skip


class TokenRefused(ValueError):
    """rmw_zenoh's parser returns nullptr for this token (the message says why)."""


@dataclass(frozen=True)
class Entity:
    domain_id: int
    zid: str
    kind: str
    namespace: str
    node: str
    topic: str | None = None
    type_name: str | None = None
    type_hash: str | None = None
    qos: dict | None = None


def _number(text: str, default: int) -> int:
    if not text:
        return default
    if not text.isdigit():  # strtoul would leave something over (or convert nothing)
        raise TokenRefused(f"invalid qos keyexpr: {text!r} is not a number")
    return int(text)


def parse_qos(text: str) -> dict:
    """`keyexpr_to_qos`."""
    parts = text.split(":")
    if len(parts) < 6:
        raise TokenRefused(f"invalid qos keyexpr: {len(parts)} ':' parts, not 6: {text!r}")
    history = parts[2].split(",")
    deadline, lifespan, liveliness = (parts[i].split(",") for i in (3, 4, 5))
    if len(history) < 2 or len(deadline) < 2 or len(lifespan) < 2 or len(liveliness) < 3:
        raise TokenRefused(f"invalid qos keyexpr: too few ',' fields: {text!r}")
    try:
        qos = {
            "history": HISTORY[history[0]] if history[0] else DEFAULTS["history"],
            "reliability": RELIABILITY[parts[0]] if parts[0] else DEFAULTS["reliability"],
            "durability": DURABILITY[parts[1]] if parts[1] else DEFAULTS["durability"],
            "liveliness": LIVELINESS[liveliness[0]] if liveliness[0] else DEFAULTS["liveliness"],
        }
    except KeyError as e:
        raise TokenRefused(f"invalid qos keyexpr: no such value {e}: {text!r}") from None
    qos["depth"] = _number(history[1], DEFAULTS["depth"])
    for name, value in (("deadline", deadline), ("lifespan", lifespan), ("lease", liveliness[1:])):
        qos[name] = (_number(value[0], -1), _number(value[1], -1))  # -1: infinite (default)
    return qos


def demangle(name: str) -> str:
    return name.replace("%", "/")


def parse_token(key: str) -> Entity:
    """`Entity::make(keyexpr)`: the entity, or TokenRefused."""
    parts = key.split("/")
    if len(parts) < NODE_NAME + 1:
        raise TokenRefused(f"invalid liveliness token with {len(parts)} parts: {key}")
    if any(not p for p in parts):
        raise TokenRefused(f"invalid liveliness token with empty parts: {key}")
    if parts[0] != ADMIN_SPACE:
        raise TokenRefused("liveliness token with invalid admin space")
    kind = parts[5]
    if kind not in ENTITIES:
        raise TokenRefused(f"liveliness token with invalid entity {kind}")
    if not parts[1].isdigit():
        raise TokenRefused(f"domain id {parts[1]!r}: std::stoul throws")
    entity = {
        "domain_id": int(parts[1]),
        "zid": parts[2],
        "kind": kind,
        "namespace": demangle(parts[7]),
        "node": demangle(parts[8]),
    }
    if kind == "NN":
        return Entity(**entity)
    if len(parts) < TOPIC_QOS + 1:
        raise TokenRefused("liveliness token for non-node entity without required parameters")
    qos = parse_qos(parts[TOPIC_QOS])
    return Entity(
        **entity,
        topic=demangle(parts[9]),
        type_name=demangle(parts[10]),
        type_hash=demangle(parts[11]),
        qos=qos,
    )
