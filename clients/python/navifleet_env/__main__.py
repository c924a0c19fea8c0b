"""``python -m navifleet_env``: serve a Gymnasium environment over the navifleet environment
protocol until SIGINT/SIGTERM. Prints ``ready <reset key>`` on stdout once it serves."""

import argparse
import importlib
import importlib.util
import json
import os
import signal
import sys
import threading

from .server import file_config, serve_forever, zenoh_config


def load_factory(spec):
    """``module:function`` or ``path/to/file.py:function`` → the function."""
    target, sep, name = spec.rpartition(":")
    if not sep or not target or not name:
        raise SystemExit(f"--env {spec!r}: expected module:function or file.py:function")
    if target.endswith(".py"):
        mod_spec = importlib.util.spec_from_file_location(os.path.splitext(os.path.basename(target))[0], target)
        if mod_spec is None or mod_spec.loader is None:
            raise SystemExit(f"--env: cannot load {target}")
        module = importlib.util.module_from_spec(mod_spec)
        mod_spec.loader.exec_module(module)
    else:
        module = importlib.import_module(target)
    try:
        return getattr(module, name)
    except AttributeError:
        raise SystemExit(f"--env: {target} has no {name}") from None


def parse_env_args(pairs):
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"--env-arg {pair!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m navifleet_env", description=__doc__)
    p.add_argument("--env", required=True,
                   help="the environment factory, module:function or file.py:function; it returns a "
                        "gymnasium.Env whose reset puts a TopoMap in info['topomap'] (see TopoMapWrapper)")
    p.add_argument("--env-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="keyword argument of the factory (JSON values are parsed), repeatable")
    p.add_argument("--env-id", default=os.environ.get("NAVIFLEET_ENV_ID", "sim-1"),
                   help="the environment id: keys nf/<deployment>/env/<env-id>/{reset,act} (default sim-1)")
    p.add_argument("--deployment", default=os.environ.get("NAVIFLEET_DEPLOYMENT", "dev"))
    p.add_argument("--mode", choices=["peer", "client"], default=None, help="Zenoh mode (default peer)")
    p.add_argument("--connect", action="append", default=None,
                   help="Zenoh endpoint to connect to, repeatable (default tcp/127.0.0.1:7447, the hub)")
    p.add_argument("--listen", action="append", default=None, help="Zenoh endpoint to listen on (default tcp/127.0.0.1:0)")
    p.add_argument("--control-hz", type=float, default=4.0, help="control periods per second of the robot (4)")
    p.add_argument("--max-v", type=float, default=0.3, help="the robot's top speed, m/s (0.3)")
    p.add_argument("--max-w", type=float, default=0.4, help="the robot's top turn rate, rad/s (0.4)")
    p.add_argument("--action", choices=["velocity", "waypoint"], default="velocity")
    p.add_argument("--image-encoding", choices=["jpeg", "rgb8"], default="jpeg")
    p.add_argument("--jpeg-quality", type=int, default=90)
    p.add_argument("--image-key", default="image", help="the image in a dict observation (image)")
    p.add_argument("--pose-key", default="pose", help="the (x, y, yaw) pose in info or the observation (pose)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="a Zenoh config file, e.g. the node-<env-id>.json5 navifleet-ops generates for a deployment "
                        "with mTLS and access control; --mode, --connect and --listen, when given, replace its values")
    p.add_argument("--episode-log", help="append one JSON line per episode (task, actions, poses, outcome)")
    args = p.parse_args(argv)

    env = load_factory(args.env)(**parse_env_args(args.env_arg))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    def ready(server):
        print(f"ready {server.reset_key}", flush=True)

    if args.zenoh_config:
        config = file_config(args.zenoh_config, connect=args.connect, listen=args.listen, mode=args.mode)
    else:
        config = zenoh_config(connect=args.connect or ["tcp/127.0.0.1:7447"],
                              listen=args.listen or ["tcp/127.0.0.1:0"], mode=args.mode or "peer")
    serve_forever(env, deployment=args.deployment, env_id=args.env_id, config=config, stop=stop, ready=ready,
                  control_rate_hz=args.control_hz, max_v=args.max_v, max_w=args.max_w, action=args.action,
                  image_encoding=args.image_encoding, jpeg_quality=args.jpeg_quality, image_key=args.image_key,
                  pose_key=args.pose_key, episode_log=args.episode_log)
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
