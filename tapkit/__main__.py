"""``python -m tapkit``: load plugins, register configs, run Hydra.

Usage::

    python -m tapkit +method=surgmotion                   # the embedded demo
    python -m tapkit +method=flow_chain data=video data.path=clip.mp4
    python -m tapkit -m +method=surgmotion loss.mask.value=0,1     # a multirun
    python -m tapkit -m +method=flow_chain data=surgicalmotion data.root=DIR data.sequence=all
    python -m tapkit plugins                              # plugins, components, failures
    python -m tapkit export RUN_DIR --format csv|json|npz # convert a run's tracks.npz

Errors in the user's input, configuration or environment (a :class:`~tapkit.errors.TapkitError`,
a Hydra config error such as an unknown option, a full disk anywhere in the run) print one
message (no traceback) and exit with status 2; ``TAPKIT_DEBUG=1`` or ``debug=true`` (or
Hydra's ``HYDRA_FULL_ERROR=1``) shows the traceback.
"""

from __future__ import annotations

import errno
import logging
import os
import sys
from pathlib import Path
from typing import Any

from tapkit.errors import ConfigError, DataError, TapkitError

log = logging.getLogger("tapkit")

#: Exit status for errors in the user's input, configuration or environment.
EXIT_USER_ERROR = 2


#: Exit statuses of a run stopped by SIGINT (Ctrl+C) and SIGTERM (128 + the signal number).
EXIT_SIGINT, EXIT_SIGTERM = 130, 143


class _Stopped(BaseException):
    """Ends the command (a multirun's other jobs included) after an interrupted training run
    was reported; carries the exit status."""

    def __init__(self, status: int) -> None:
        super().__init__(status)
        self.status = status


#: OSError numbers that mean "no room left" (ENOSPC, EDQUOT, EFBIG).
DISK_FULL = {errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC), errno.EFBIG}


def _debug_requested(argv: list[str]) -> bool:
    return (os.environ.get("TAPKIT_DEBUG", "") not in ("", "0") or "debug=true" in argv
            or os.environ.get("HYDRA_FULL_ERROR", "") not in ("", "0"))


def user_error(exc: BaseException) -> TapkitError | None:
    """The one-message error to report for ``exc``, or None for a bug (whose traceback shows).

    A :class:`TapkitError` is itself; an OSError saying the disk is full, wherever in the run
    it was raised (a library's own write included), is the :class:`DataError` tapkit's atomic
    writes give.
    """
    if isinstance(exc, TapkitError):
        return exc
    if isinstance(exc, OSError) and exc.errno in DISK_FULL:
        if exc.filename:
            from tapkit.data.atomic import _write_error

            return _write_error(Path(os.fsdecode(exc.filename)), exc)
        return DataError(
            f"could not write a file: {exc.strerror or exc} (the disk may be full)",
            hint="free space on the disk holding the run dir and the cache (cache_dir=...), or "
            "write the run elsewhere (hydra.run.dir=...)",
        )
    return None


def _hydra_config_error(exc: BaseException) -> str | None:
    """The message of a Hydra composition or override error (unknown option, group or value),
    as Hydra prints it; None for any other exception."""
    from hydra.errors import CompactHydraException
    from omegaconf.errors import OmegaConfBaseException

    if not isinstance(exc, CompactHydraException):
        return None
    message = str(exc)
    cause = exc.__cause__
    if isinstance(cause, OmegaConfBaseException):
        message += f"\n{cause}" + _moved_key_hint(cause)
        valid = _valid_keys(cause)
        if valid:
            node = (getattr(cause, "full_key", "") or "").rpartition(".")[0] or "this node"
            message += f"\nvalid keys of {node}: {', '.join(valid)}"
    return message


#: Keys renamed when loss terms became registered components (tapkit 0.2): old -> new.
MOVED_KEYS = {
    "loss.mask_loss": "loss.mask.form",
    "loss.mask_tissue_weight": "loss.mask.tissue_weight",
    "loss.mask_margin": "loss.mask.margin",
    "loss.layer_margin": "loss.layers.margin",
    "loss.match_fraction": "loss.long_term.match_fraction",
    "loss.scene_flow_points": "loss.scene_flow.points",
    "loss.flow_validity": "loss.flow.validity and loss.flow_grad.validity",
    "loss.layer_split": "render.layer_split",
    "loss.layered_correspondence": "render.layered_correspondence",
}


def _moved_key_hint(error: BaseException) -> str:
    """"<old> is now <new>" for a key renamed in the redesign, else ""."""
    key = str(getattr(error, "full_key", "") or "")
    if key in MOVED_KEYS:
        return f"\n{key} is now {MOVED_KEYS[key]}"
    if key in ("loss.flow", "loss.depth_range", "loss.scene_flow", "loss.sphere"):
        return f"\na loss term's weight is now {key}.value"
    return ""


def _valid_keys(error: BaseException) -> list[str]:
    """The fields of the config dataclass an unknown-key error is about (empty if none)."""
    import dataclasses

    from omegaconf.errors import ConfigAttributeError, ConfigKeyError

    if not isinstance(error, (ConfigAttributeError, ConfigKeyError)):
        return []
    kind = getattr(error, "object_type", None)
    if not (isinstance(kind, type) and dataclasses.is_dataclass(kind)):
        return []
    return sorted(f.name for f in dataclasses.fields(kind))


def list_plugins(stream=None) -> int:
    """Print every plugin, its version and components, and the plugins that failed (to
    ``stream``, default the current ``sys.stdout``, looked up at call time)."""
    stream = sys.stdout if stream is None else stream
    from tapkit.plugins import get_host
    from tapkit.registry import KINDS

    host = get_host()
    by_plugin: dict[str, list[str]] = {}
    for spec in host.registry.specs():
        by_plugin.setdefault(spec.plugin, []).append(f"{spec.kind}={spec.name}")
    print("tapkit plugins:", file=stream)
    for plugin in host.plugins:
        components = ", ".join(by_plugin.get(plugin.name, [])) or "(no components)"
        print(f"  {plugin.name} {plugin.version} [{plugin.source}]: {components}", file=stream)
    if host.failures:
        print("failed to load:", file=stream)
        for failure in host.failures:
            print(f"  {failure.name} ({failure.module}, {failure.source}): {failure.error}",
                  file=stream)
    print("components by kind:", file=stream)
    for kind in KINDS:
        print(f"  {kind}: {', '.join(host.registry.names(kind)) or '(none)'}", file=stream)
    return 0


def _method_chosen(argv: list[str]) -> bool:
    overrides = [a for a in argv if not a.startswith("-")]
    return any(a.startswith(("+method=", "method=", "tracker=", "+tracker=")) for a in overrides)


def print_usage(stream=None) -> int:
    """``python -m tapkit --help`` without a method: the usage, the methods and the groups."""
    from tapkit.config import conf_dir

    stream = sys.stdout if stream is None else stream
    methods = sorted(p.stem for p in (conf_dir() / "method").glob("*.yaml"))
    print((__doc__ or "").split("\n\nErrors")[0].strip(), file=stream)
    print(f"\nmethods (+method=<name>): {', '.join(methods)}", file=stream)
    print("every option of a method: python -m tapkit +method=<name> --help (Hydra's help) or "
          "--cfg job (the composed config); docs/config.md lists them", file=stream)
    return 0


def _check_method_chosen(argv: list[str]) -> None:
    if _method_chosen(argv):
        return
    if any(a.startswith(("--help", "-h", "--cfg", "--info", "--hydra-help", "-c")) for a in argv):
        return
    raise TapkitError(
        "no method chosen",
        hint="add +method=<name>: flow_chain, mft, omnimotion or surgmotion "
        "(e.g. python -m tapkit +method=surgmotion)",
    )


def main(argv: list[str] | None = None) -> int:
    """The command line. Returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = _debug_requested(argv)
    try:
        if argv[:1] == ["plugins"]:
            return list_plugins()
        if argv[:1] == ["export"]:
            from tapkit.data.export import export_main

            return export_main(argv[1:])
        if argv[:1] in (["--version"], ["version"]):
            import tapkit

            print(f"tapkit {tapkit.__version__}")
            return 0
        if argv[:1] in (["--help"], ["-h"]) and not _method_chosen(argv):
            return print_usage()
        _check_method_chosen(argv)
        return _run_hydra(argv)
    except _Stopped as stopped:  # an interrupted training run, already reported
        return stopped.status
    except KeyboardInterrupt:  # Ctrl+C outside training (e.g. while preprocessing)
        if debug:
            raise
        print("tapkit: interrupted; rerun the same command to resume (finished work is "
              "cached)", file=sys.stderr)
        return EXIT_SIGINT
    except Exception as error:
        # What Hydra raises before or around the job (a config error, a full disk while it
        # saves <run dir>/.hydra/) arrives here: _run_hydra makes Hydra re-raise.
        if debug:
            raise
        user = user_error(error)
        message = str(user) if user is not None else _hydra_config_error(error)
        if message is None:
            raise
        print(f"tapkit: error: {message}", file=sys.stderr)
        return EXIT_USER_ERROR


def _run_hydra(argv: list[str]) -> int:
    import hydra
    from omegaconf import DictConfig

    from tapkit.config import conf_dir, register_configs
    from tapkit.plugins import get_host
    from tapkit.sweep import expand_all

    argv = expand_all(argv)  # data.sequence=all -> every sequence of the dataset, as a sweep
    host = get_host()  # logs each plugin that fails to load (once)
    register_configs(host)
    paths = host.searchpaths()
    if paths:
        argv.append(f"hydra.searchpath=[{','.join(paths)}]")

    status: dict[str, Any] = {"code": 0, "started": False}
    debug = _debug_requested(argv)  # before HYDRA_FULL_ERROR is set below

    @hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="config")
    def task(cfg: DictConfig) -> float | None:
        from tapkit.engine.interrupt import TrainingInterrupted
        from tapkit.pipeline import run_pipeline

        status["started"] = True
        try:
            # Validation and the device check come first inside: nothing is read before.
            result = run_pipeline(cfg, host)
        except TrainingInterrupted as stopped:
            # Nothing was written as a result; the checkpoint is kept for the rerun.
            log.error("%s", stopped.message)
            raise _Stopped(stopped.exit_status) from None
        except Exception as error:
            user = user_error(error)
            if user is None or debug or cfg.get("debug", False):
                raise
            log.error("%s", user)
            status["code"] = EXIT_USER_ERROR
            # In a multirun the other jobs go on; a single run stops with the status.
            return None
        return result

    saved_argv, saved_full_error = sys.argv, os.environ.get("HYDRA_FULL_ERROR")
    sys.argv = [saved_argv[0] if saved_argv else "tapkit", *argv]
    # Hydra would print its own trimmed traceback and exit 1; let main() report instead.
    os.environ["HYDRA_FULL_ERROR"] = "1"
    try:
        task()
    except OSError as error:
        if status.get("started") or user_error(error) is not None:
            raise
        # Hydra creates the run dir before the job starts.
        raise ConfigError(
            f"cannot create the run dir {error.filename or ''}: {error.strerror or error}",
            hint="choose another run dir (hydra.run.dir=...); a file may be in the way",
        ) from None
    finally:
        sys.argv = saved_argv
        if saved_full_error is None:
            os.environ.pop("HYDRA_FULL_ERROR", None)
        else:
            os.environ["HYDRA_FULL_ERROR"] = saved_full_error
    return status["code"]


if __name__ == "__main__":
    sys.exit(main())
