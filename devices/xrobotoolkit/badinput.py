"""Counting bad input: every kind counted, each kind logged once (then only counted)."""

from __future__ import annotations

import logging

from xrtk.plausibility import KindCounter

log = logging.getLogger("xrtk.xrobotoolkit")

#: every kind of bad input, with what it means (the keys of ``health()["bad_input"]``)
KINDS: dict[str, str] = {
    "junk_bytes": "bytes skipped while scanning for a frame head (0x3F)",
    "bad_tail": "frames dropped because the tail byte was not 0xA5",
    "oversize": "length fields beyond max_frame_bytes (refused without waiting for the bytes)",
    "unknown_cmd": "a 0x3F followed by a command no headset sends (treated as junk)",
    "truncated": "connections closed in the middle of a frame",
    "utf8": "payloads that are not valid UTF-8",
    "json": "payloads that are not JSON (or not the JSON shape of a tracking object)",
    "envelope": "function envelopes without a string functionName and a string value (e.g. value an object)",
    "bad_number": "pose or velocity strings that are not 7 (6) comma-separated numbers",
    "nonfinite": "NaN or Inf in a pose or velocity",
    "nesting": "payloads whose JSON nests deeper than max_json_depth (dropped before decoding)",
    "bad_string": "strings out of bounds: tracker serials, function names, app versions (over 64 "
    "characters or not printable)",
    "bad_quaternion": "non-unit quaternions (section dropped)",
    "untracked": "sections whose quaternion is all zeros: the headset does not track them (section dropped)",
    "joint_count": "hands without 26 joints, bodies without 24, motion len beyond its joints (section dropped)",
    "before_identification": "frames received before the first 0x19 identified the headset (dropped)",
    "not_allowed": "connections refused by the address or serial allowlist",
    "connection_cap": "connections refused because max_connections were open",
    "ident_timeout": "connections closed because they did not identify in time",
    "heartbeat_timeout": "headsets dropped after heartbeat_timeout_s without a 0x23 heartbeat (tracking alone does not count)",
    "superseded": "tracking frames not decoded because a newer one arrived in the same read (latest-value)",
    "internal_error": "exceptions inside xrtk while handling one frame (that frame is dropped, the "
    "headset stays connected; a bug: please report)",
    "send_failed": "frames to a headset that could not be written (socket full or closed)",
}

#: kinds that are normal operation and logged at INFO rather than WARNING
QUIET = frozenset({"superseded", "untracked"})


class BadInput(KindCounter):
    """Bad-input counters of the headset link (kinds: :data:`KINDS`), each kind logged once."""

    def __init__(self, logger: logging.Logger | None = None, prefix: str = "xrobotoolkit"):
        super().__init__(KINDS, logger or log, prefix, QUIET)
