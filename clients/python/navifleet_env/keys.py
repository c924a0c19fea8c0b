"""The environment server's key expressions, as ``protocol/src/keys/environment.rs`` builds them:
``nf/<deployment>/env/<env>/reset`` and ``nf/<deployment>/env/<env>/act``. Every variable segment
is an id of 1-64 bytes of ``[A-Za-z0-9_-]`` (``protocol/src/ids.rs``)."""

import re

ROOT = "nf"
_SEGMENT = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_id(what, value):
    """``value`` if it is a valid key segment, else ``ValueError`` naming ``what``."""
    if not isinstance(value, str) or not _SEGMENT.match(value):
        raise ValueError(f"invalid {what} {value!r}: must be 1-64 of [A-Za-z0-9_-]")
    return value


def env_reset(deployment, env):
    """``nf/<deployment>/env/<env>/reset``: query payload EnvReset, reply EnvStarted or EnvRefusal."""
    return f"{ROOT}/{check_id('deployment', deployment)}/env/{check_id('environment id', env)}/reset"


def env_act(deployment, env):
    """``nf/<deployment>/env/<env>/act``: query payload EnvAct, reply EnvStep or EnvRefusal."""
    return f"{ROOT}/{check_id('deployment', deployment)}/env/{check_id('environment id', env)}/act"
