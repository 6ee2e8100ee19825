"""Serve a trained checkpoint: ``python -m vla_jax.serve --checkpoint DIR [--host 127.0.0.1] [--port 8000]``.

Loads the checkpoint and its dataset statistics, merges LoRA, compiles and warms up, and only
then accepts connections. Limits are changed with ``--set KEY=VALUE`` (the fields of
``ServerLimits``: ``--set max_clients=2 --set max_prompt_chars=128``), type-checked like every
other config override. Binds to 127.0.0.1 unless told otherwise: the protocol has no
authentication, so only expose it on a network you trust.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import logging
import signal
import sys

from vla_jax.config.overrides import ConfigError, apply_overrides, parse_assignments
from vla_jax.inference.checkpoint_policy import CheckpointPolicy
from vla_jax.serve.server import PolicyServer, ServerLimits

log = logging.getLogger("vla_jax.serve")


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


async def _serve(server: PolicyServer) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, server.stop)
    await server.run()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m vla_jax.serve", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", required=True, help="a training run's checkpoint directory")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=8000, help="0 picks a free port (printed when ready)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a ServerLimits field, e.g. --set max_clients=2")
    args = parser.parse_args(argv)

    try:  # ServerLimits' own range checks raise ValueError, the override machinery ConfigError
        limits = apply_overrides(ServerLimits(), parse_assignments(args.overrides))
    except (ConfigError, ValueError) as err:
        print(f"error: --set: {err}", file=sys.stderr)
        return 2
    # force: absl (imported by orbax) installs a root handler first, which would swallow INFO lines
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", force=True)
    if not _is_loopback(args.host):
        log.warning("binding to %s: the protocol has no authentication; expose it only on a trusted network", args.host)
    try:
        policy = CheckpointPolicy.load(args.checkpoint, step=args.step)
    except (OSError, ValueError) as err:  # a wrong directory, tokenizer or checkpoint: one line, no traceback
        print(f"error: --checkpoint: {err}", file=sys.stderr)
        return 1
    log.info("loaded %s (%d parameters) from %s", policy.spec.model_size, policy.spec.n_params, args.checkpoint)
    asyncio.run(_serve(PolicyServer(policy, limits, args.host, args.port)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
