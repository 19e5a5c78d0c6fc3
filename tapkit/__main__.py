"""``python -m tapkit``: load plugins, register configs, run Hydra.

Usage::

    python -m tapkit +method=surgmotion                   # the embedded demo
    python -m tapkit +method=flow_chain data=video data.path=clip.mp4
    python -m tapkit -m +method=surgmotion loss.mask.value=0,1     # a multirun
    python -m tapkit plugins                              # plugins, components, failures

Errors in the user's input print one message (no traceback) and exit with status 2;
``TAPKIT_DEBUG=1`` or ``debug=true`` shows the traceback.
"""

from __future__ import annotations

import logging
import os
import sys

from tapkit.errors import TapkitError

log = logging.getLogger("tapkit")

#: Exit status for errors in the user's input, configuration or environment.
EXIT_USER_ERROR = 2


def _debug_requested(argv: list[str]) -> bool:
    return os.environ.get("TAPKIT_DEBUG", "") not in ("", "0") or "debug=true" in argv


def list_plugins(stream=sys.stdout) -> int:
    """Print every plugin, its version and components, and the plugins that failed."""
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


def _check_method_chosen(argv: list[str]) -> None:
    overrides = [a for a in argv if not a.startswith("-")]
    if any(a.startswith(("+method=", "method=", "tracker=", "+tracker=")) for a in overrides):
        return
    if any(a.startswith(("--help", "-h", "--cfg", "--info", "--hydra-help", "-c")) for a in argv):
        return
    raise TapkitError(
        "no method chosen",
        hint="add +method=<name>: flow_chain, omnimotion or surgmotion "
        "(e.g. python -m tapkit +method=surgmotion)",
    )


def main(argv: list[str] | None = None) -> int:
    """The command line. Returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = _debug_requested(argv)
    try:
        if argv[:1] == ["plugins"]:
            return list_plugins()
        if argv[:1] in (["--version"], ["version"]):
            import tapkit

            print(f"tapkit {tapkit.__version__}")
            return 0
        _check_method_chosen(argv)
        return _run_hydra(argv)
    except TapkitError as error:
        if debug:
            raise
        print(f"tapkit: error: {error}", file=sys.stderr)
        return EXIT_USER_ERROR


def _run_hydra(argv: list[str]) -> int:
    import hydra
    from omegaconf import DictConfig

    from tapkit.config import conf_dir, register_configs
    from tapkit.plugins import get_host

    host = get_host()
    register_configs(host)
    for failure in host.failures:
        log.warning("plugin %s failed to load: %s", failure.name, failure.error)
    paths = host.searchpaths()
    if paths:
        argv.append(f"hydra.searchpath=[{','.join(paths)}]")

    status = {"code": 0}

    @hydra.main(version_base="1.3", config_path=str(conf_dir()), config_name="config")
    def task(cfg: DictConfig) -> float | None:
        from tapkit.pipeline import run_pipeline

        try:
            result = run_pipeline(cfg, host)
        except TapkitError as error:
            if cfg.get("debug", False) or _debug_requested([]):
                raise
            log.error("%s", error)
            status["code"] = EXIT_USER_ERROR
            # In a multirun the other jobs go on; a single run stops with the status.
            return None
        return result

    saved = sys.argv
    sys.argv = [saved[0] if saved else "tapkit", *argv]
    try:
        task()
    finally:
        sys.argv = saved
    return status["code"]


if __name__ == "__main__":
    sys.exit(main())
