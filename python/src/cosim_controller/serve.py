"""``serve``: a controller process with the flags of every cosim controller process
(docs/controllers.md), for a law written in Python.
"""

import argparse
import os
import shutil
import signal
import subprocess
import sys
from typing import Any, Callable, Dict, Optional

from .link import ControllerLink, LinkError
from .model import Model, ModelError
from .runtime import ControllerError, Law, Runtime, run

try:  # Python 3.11+
    import tomllib
except ImportError:  # pragma: no cover - older Pythons
    import tomli as tomllib  # type: ignore


class ParamError(ValueError):
    """A parameter of the configuration's ``[controller.NAME]`` table is wrong."""


class Params:
    """The configuration's ``[controller.NAME]`` table. ``get`` takes a key out (with a default
    and a check); ``finish`` refuses every key nobody took, by name."""

    def __init__(self, table: Dict[str, Any], where: str):
        self._table = dict(table)
        self._taken = set()
        self.where = where

    def get(self, key: str, default: Any = None, check: Optional[Callable[[Any], Optional[str]]] = None):
        self._taken.add(key)
        if key not in self._table:
            return default
        value = self._table[key]
        problem = check(value) if check else None
        if problem:
            raise ParamError(f"{self.where}.{key}: {problem} (got {value!r})")
        return value

    def finish(self) -> None:
        unknown = sorted(set(self._table) - self._taken)
        if unknown:
            known = ", ".join(sorted(self._taken)) or "none"
            raise ParamError(f"{self.where}.{unknown[0]}: unknown parameter (known: {known})")


def _parser(name: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=name,
        description=f"cosim controller {name!r}: answers the plant of run ID over iceoryx2.",
    )
    p.add_argument("--run", "--run-id", dest="run", metavar="ID", required=True, help="run id shared with the plant")
    p.add_argument("--config", metavar="FILE", required=True, help="run configuration (TOML), the plant's")
    p.add_argument("--no-torque-limits", action="store_true", help="the limits are removed (must match the plant)")
    p.add_argument("--wait", choices=["spin", "hybrid", "block"], default="hybrid", help="how to wait for each state")
    p.add_argument(
        "--transport",
        type=_transport,
        default="iceoryx2",
        help="transport to the plant: iceoryx2 (or ipc, the same); this package speaks no other",
    )
    p.add_argument("--model", metavar="FILE", help="model.json of the run (default: ask `cosim model`)")
    return p


def _transport(value: str) -> str:
    """The transport named as the plant and the launcher name it: iceoryx2, or ipc for it. Zenoh
    and in-process are refused by name: this package speaks iceoryx2 only."""
    v = value.strip().lower()
    if v in ("iceoryx2", "ipc"):
        return "iceoryx2"
    if v == "zenoh":
        raise argparse.ArgumentTypeError(
            "zenoh: this package speaks iceoryx2 only; run the plant on this host with --transport iceoryx2 "
            "(or use the Rust controller runtime, which speaks Zenoh)"
        )
    if v in ("in-process", "inprocess"):
        raise argparse.ArgumentTypeError(
            "in-process runs a built-in controller inside the launcher's process; a Python controller "
            "is a process of its own: use --transport iceoryx2"
        )
    raise argparse.ArgumentTypeError(f"unknown transport {value!r}; known: iceoryx2 (also: ipc = iceoryx2)")


def load_model(config: str, no_torque_limits: bool, model_json: Optional[str]) -> Model:
    """The run's model: ``model_json`` when given, else what ``cosim model --config`` prints
    (``$COSIM_BIN``, which the launcher sets, or ``cosim`` on PATH)."""
    if model_json:
        m = Model.from_file(model_json)
        return m.without_torque_limits() if no_torque_limits else m
    cosim = os.environ.get("COSIM_BIN") or shutil.which("cosim")
    if not cosim:
        raise ModelError(
            "no model: pass --model model.json, or put `cosim` on PATH (or set COSIM_BIN) so "
            "that the model can be read with `cosim model --config FILE`"
        )
    cmd = [cosim, "model", "--config", config] + (["--no-torque-limits"] if no_torque_limits else [])
    try:
        out = subprocess.run(cmd, capture_output=True, text=True)
    except OSError as e:
        raise ModelError(f"cannot run `{' '.join(cmd)}`: {e}") from None
    if out.returncode != 0:
        raise ModelError(f"`{' '.join(cmd)}` failed: {out.stderr.strip()}")
    return Model.from_json(out.stdout, source=f"`{' '.join(cmd)}`")


def serve(name: str, build: Callable[[Model, Params], Law], argv=None) -> int:
    """Runs the controller process: parses the flags, reads the model and the parameters of
    ``[controller.NAME]``, builds the law with ``build(model, params)``, connects to the plant
    and answers it until it ends the run. Ctrl-C or SIGTERM sends the plant an Abort ("stopped
    by a signal") and ends the process. Returns the exit status (0 after the plant's End);
    errors go to stderr as ``NAME: error: …``."""
    args = _parser(name).parse_args(argv)
    stopped = []

    def on_signal(signum, _frame):
        stopped.append(signum)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    link = None
    try:
        try:
            with open(args.config, "rb") as f:
                cfg = tomllib.load(f)
        except OSError as e:
            raise ParamError(f"{args.config}: {e.strerror}") from None
        except tomllib.TOMLDecodeError as e:
            raise ParamError(f"{args.config}: {e}") from None
        model = load_model(args.config, args.no_torque_limits, args.model)
        if model.dt_ns is None:
            raise ModelError("the model description carries no dt_ns (make it with `cosim model --config`)")
        controller = cfg.get("controller", {})
        section = controller.get(name, {}) if isinstance(controller, dict) else None
        if not isinstance(section, dict):
            raise ParamError(f"{args.config}: controller.{name} must be a table")
        params = Params(section, f"{args.config}: controller.{name}")
        law = build(model, params)
        params.finish()
        transport = cfg.get("transport", {})
        if not isinstance(transport, dict):
            raise ParamError(f"{args.config}: transport must be a table")
        timeouts = {}
        for key, default in (("connect_timeout", 30.0), ("step_timeout", 10.0)):
            v = transport.get(key, default)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (1e-3 <= v <= 86400):
                raise ParamError(f"{args.config}: transport.{key}: {v!r} must be in [0.001, 86400] s")
            timeouts[key] = float(v)
        runtime = Runtime(model, law, name, model.dt_ns)
        link = ControllerLink(args.run, args.wait, stop=lambda: bool(stopped))
        def waiting():
            print(
                f"{name}: run {args.run}: waiting for the plant (one started with --run "
                f"{args.run} and the same configuration)",
                file=sys.stderr,
            )

        n = run(runtime, link, timeouts["connect_timeout"], timeouts["step_timeout"], waiting)
        print(f"{name}: answered {n} steps", file=sys.stderr)
        return 0
    except (ParamError, ModelError, ControllerError, LinkError) as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return 1
    finally:
        if link is not None:
            link.close()
