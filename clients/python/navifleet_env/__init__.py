"""navifleet-env: serve any Gymnasium environment with image observations to navifleet over its
environment protocol (docs/environment-protocol.md), so that an outside simulator can be driven
by the fleet agent (``[environment] kind = "zenoh"``) and by distributed evaluation
(``navifleet-worker serve --eval-environment zenoh``).

    from navifleet_env import EnvServer, EnvService, TopoMap, TopoMapWrapper, serve_forever

The command line: ``python -m navifleet_env --env my_sim:make_env --env-id sim-1``.
"""

from .codec import DecodeError, UnsupportedVersion, PROTOCOL_VERSION
from .server import EnvServer, EnvService, TaskError, serve_forever, zenoh_config
from .topomap import TopoMap, TopoMapWrapper, load_folder, pose_of

__version__ = "0.1.0"

__all__ = [
    "DecodeError", "UnsupportedVersion", "PROTOCOL_VERSION", "EnvServer", "EnvService", "TaskError",
    "serve_forever", "zenoh_config", "TopoMap", "TopoMapWrapper", "load_folder", "pose_of",
]
