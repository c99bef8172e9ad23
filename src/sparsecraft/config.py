"""Config helpers shared by every entry point: the config folder, resolvers, and composition."""

from __future__ import annotations

import hashlib
import re
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hydra.experimental.callback import Callback
from omegaconf import OmegaConf

if TYPE_CHECKING:
    from omegaconf import DictConfig, ListConfig

CONFIG_DIR = Path(__file__).resolve().parents[2] / "conf"
MAX_RUN_ID_LENGTH = 120


def run_id(override_dirname: str) -> str:
    """A folder name for a set of command-line overrides: readable, no path separators, bounded length
    (long ones end in a hash so that distinct commands never share a folder)."""
    if not override_dirname:
        return "default"
    safe = re.sub(r"[^A-Za-z0-9_.,=+-]+", "_", override_dirname).strip("._") or "run"
    if len(safe) > MAX_RUN_ID_LENGTH:
        digest = hashlib.sha1(override_dirname.encode()).hexdigest()[:10]
        safe = f"{safe[: MAX_RUN_ID_LENGTH - 11]}-{digest}"
    return safe


def register_resolvers() -> None:
    if not OmegaConf.has_resolver("sc_run_id"):
        OmegaConf.register_new_resolver("sc_run_id", run_id)


register_resolvers()


# Settings counted in training steps that together make a run's schedule; preset=cpu rescales them all
# with trainer.max_steps, so that a shorter run keeps the shape of the experiment's schedule.
SCHEDULE_STEP_KEYS = (
    "trainer.val_check_interval",
    "callbacks.checkpoint.every_n_train_steps",
    "callbacks.progressive.sdf_levels.update_steps",
    "callbacks.progressive.sdf_levels.start_step",
    "callbacks.progressive.background_levels.update_steps",
    "callbacks.progressive.background_levels.start_step",
    "callbacks.progressive.pool_every_n_steps",
    "callbacks.occupancy.warmup_steps",
    "system.lr_schedule.constant_steps",
    "system.lr_schedule.warmup_steps",
    "system.cos_anneal_steps",
)
# Per-level steps also follow the level count, so that the last level arrives at the same fraction.
LEVEL_STEP_KEYS = {
    "callbacks.progressive.sdf_levels.update_steps": "model.sdf_field.n_levels",
    "callbacks.progressive.background_levels.update_steps": "model.background_field.n_levels",
}


def user_value_overrides(task_overrides: list[str], group_names: set[str]) -> list[str]:
    """The command line's ``key=value`` overrides (group choices and deletions left out), as a dotlist."""
    values = []
    for override in task_overrides:
        key, separator, _ = override.partition("=")
        key = key.lstrip("+")
        if not separator or key.startswith("~") or key in group_names or key.startswith("hydra."):
            continue
        values.append(override.lstrip("+"))
    return values


def merge_overlay(cfg: DictConfig, group: str, choice: str | None, user_overrides: list[str]) -> DictConfig:
    """Merge ``conf/<group>/<choice>.yaml`` on top of the composed config, then the user's own
    command-line values once more, so that they win over the overlay.

    ``+experiment=NAME`` is appended after every default, so it would otherwise override a debug or
    preset overlay; overlays are meant to win over the experiment (``+experiment=X debug=fast`` is
    fast), and the user over both (``debug=fast trainer.max_steps=50`` trains 50 steps).
    """
    if not choice:
        return cfg
    overlay = OmegaConf.load(CONFIG_DIR / group / f"{choice}.yaml")
    overlay.pop("defaults", None)
    _drop_sections_disabled_in(cfg, overlay)
    return merge_values(cfg, overlay, OmegaConf.from_dotlist(user_overrides))


def _drop_sections_disabled_in(cfg: DictConfig, overlay: DictConfig, prefix: str = "") -> None:
    """Remove from ``overlay`` the sections that ``cfg`` sets to null (an experiment without a
    background field): an overlay sizes what the experiment has, it does not switch parts back on."""
    for key in list(overlay.keys()):
        path = f"{prefix}{key}"
        if not OmegaConf.is_dict(overlay[key]):
            continue
        current = OmegaConf.select(cfg, path, default="__absent__")
        if current is None:
            del overlay[key]
        elif current != "__absent__":
            _drop_sections_disabled_in(cfg, overlay[key], f"{path}.")


def merge_values(cfg: DictConfig, *others: Any) -> DictConfig:
    """OmegaConf.merge that may add keys to a struct config and keeps it struct."""
    struct = OmegaConf.is_struct(cfg)
    OmegaConf.set_struct(cfg, False)
    merged = OmegaConf.merge(cfg, *others)
    OmegaConf.set_struct(merged, struct)
    return merged


def scale_schedule(
    cfg: DictConfig, experiment_max_steps: int, experiment_levels: dict[str, int | None]
) -> DictConfig:
    """Rescale every step-valued schedule setting from the experiment's ``experiment_max_steps`` to
    ``cfg.trainer.max_steps`` (and per-level steps from the experiment's level counts to cfg's).
    Interpolated values (``${trainer.max_steps}``) follow by themselves and are left alone."""
    ratio = int(cfg.trainer.max_steps) / int(experiment_max_steps)
    struct = OmegaConf.is_struct(cfg)
    OmegaConf.set_struct(cfg, False)
    terms = cfg.get("system", {}).get("losses") or {}
    keys = list(SCHEDULE_STEP_KEYS) + [f"system.losses.{name}.start_step" for name in terms]
    for key in keys:
        parent_key, _, leaf = key.rpartition(".")
        parent = OmegaConf.select(cfg, parent_key)
        if parent is None or leaf not in parent or OmegaConf.is_interpolation(parent, leaf):
            continue
        value = parent[leaf]
        if not isinstance(value, int) or isinstance(value, bool) or value == 0:
            continue
        factor = ratio
        levels_key = LEVEL_STEP_KEYS.get(key)
        if levels_key is not None and experiment_levels.get(levels_key):
            factor *= experiment_levels[levels_key] / int(OmegaConf.select(cfg, levels_key))
        parent[leaf] = max(1, round(value * factor))
    OmegaConf.set_struct(cfg, struct)
    return cfg


OVERLAY_GROUPS = ("debug", "protocol", "preset")


def plain_group_choices(task_overrides: list[str], groups: set[str]) -> list[str]:
    """The command line's group choices without the overlay groups: what composes the experiment as
    it is defined, before debug / protocol / preset and the user's values."""
    return [o for o in task_overrides if o.partition("=")[0].lstrip("+") in groups - set(OVERLAY_GROUPS)]


def apply_overlays(
    cfg: DictConfig,
    choices: dict,
    task_overrides: list[str],
    compose_experiment: Callable[[list[str]], DictConfig],
) -> DictConfig:
    """The debug, protocol and preset overlays, in that order, on top of the composed experiment, then
    the user's own values.

    choices: Hydra's group choices; task_overrides: the command line's overrides; compose_experiment:
    overrides -> composed config (Hydra's compose). A preset (``preset=cpu``) also rescales the
    experiment's step-valued schedule to its step count; the experiment's own step and level counts
    come from composing the same group choices without overlays and without the user's values.
    """
    groups = set(choices)
    user = user_value_overrides(task_overrides, groups)
    cfg = merge_overlay(cfg, "debug", choices.get("debug"), user)
    cfg = merge_overlay(cfg, "protocol", choices.get("protocol"), user)
    preset = choices.get("preset")
    if not preset:
        return cfg
    experiment = compose_experiment(plain_group_choices(task_overrides, groups))
    levels = {key: OmegaConf.select(experiment, key) for key in LEVEL_STEP_KEYS.values()}
    # The user's values count for the step count the schedule is scaled to, and win after the scaling.
    cfg = merge_overlay(cfg, "preset", preset, user)
    cfg = scale_schedule(cfg, int(experiment.trainer.max_steps), levels)
    return merge_values(cfg, OmegaConf.from_dotlist(user))


MISSING = object()


def _leaves(node: DictConfig | ListConfig, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, value) of every leaf of a config (``MISSING`` for ``???``), interpolations and
    Hydra's own section left out."""
    items = node.items_ex(resolve=False) if OmegaConf.is_dict(node) else enumerate(node)
    for key, _ in items:
        path = f"{prefix}{key}"
        if path == "hydra" or OmegaConf.is_interpolation(node, key):
            continue
        if OmegaConf.is_missing(node, key):
            yield path, MISSING
            continue
        value = node[key]
        if OmegaConf.is_config(value):
            yield from _leaves(value, f"{path}.")
        else:
            yield path, value


# Keys whose value may be of several kinds (a view spec: a count, a list, a split name, coverage:N);
# ``scene.splits.resolve_views`` checks them, naming the spec.
SEVERAL_KINDS = frozenset({"data.views", "data.test_view_spec"})


def check_values(cfg: DictConfig, reference: DictConfig) -> None:
    """Raise ConfigError naming the key when a value is missing (``???``) or of another kind than the
    same key of ``reference`` (the config the same group choices give without the command line's
    values): anything but a number where a number is expected, anything but a bool where a bool is.
    Keys the reference leaves null or does not have are not checked."""
    from sparsecraft.errors import ConfigError

    expected = dict(_leaves(reference))
    for key, value in _leaves(cfg):
        if value is MISSING:
            raise ConfigError(f"{key} must be set: it has no default (pass {key}=...)")
        default = expected.get(key)
        if default is None or default is MISSING or value is None or key in SEVERAL_KINDS:
            continue
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(f"{key}: expected true or false, got {value!r}")
        elif isinstance(default, int | float) and (
            isinstance(value, bool) or not isinstance(value, int | float)
        ):
            raise ConfigError(f"{key}: expected a number, got {value!r}")


# ------------------------------------------------------------------------ Hydra's errors, in one line
def hydra_error_message(error: Exception) -> str:
    """One line for an error Hydra raises before the run (a Hydra ``CompactHydraException``): the key or
    group choice it names, with the closest known names, instead of Hydra's multi-line report."""
    from difflib import get_close_matches

    from hydra.errors import MissingConfigException, OverrideParseException

    if isinstance(error, MissingConfigException) and error.missing_cfg_file:
        group, _, choice = error.missing_cfg_file.rpartition("/")
        options = list(error.options or [])
        near = get_close_matches(choice, options, n=1)
        hint = f"did you mean {group}={near[0]}? " if near else ""
        return f"{group}={choice}: no such option; {hint}options: {', '.join(options)}"
    if isinstance(error, OverrideParseException):
        reason = error.message.splitlines()[0] if error.message else "cannot be parsed"
        return f"cannot parse the override {error.override!r}: {reason}"
    cause = error.__cause__
    full_key = getattr(cause, "full_key", None)  # the first part of the override's key that is unknown
    parent = getattr(cause, "parent_node", None)
    overridden = re.match(r"Could not override '([^']+)'", str(error))
    if full_key and overridden and OmegaConf.is_dict(parent):
        prefix = full_key.rpartition(".")[0]
        near = get_close_matches(str(getattr(cause, "key", "")), [str(key) for key in parent], n=1)
        hint = f"; did you mean {prefix + '.' if prefix else ''}{near[0]}?" if near else ""
        key = overridden.group(1)
        return f"{key}: no such config key{hint} (+{key}=... adds a new one)"
    return " ".join(f"{error} {cause or ''}".split())


def make_run_folder(folder: Path) -> None:
    """Create the run's output folder and check that it can be written: OutputError naming it when not
    (a read-only disk or parent, another user's folder), before Hydra writes its logs there."""
    import os

    from sparsecraft.errors import OutputError

    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        blocked = Path(error.filename).parent if error.filename else folder.parent  # the folder refusing
        raise OutputError(
            f"cannot create the run folder {folder}: {error.strerror or error}; make {blocked} writable "
            "or choose another hydra.run.dir"
        ) from error
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(
            f"cannot write in the run folder {folder}: Permission denied; make it writable or choose "
            "another hydra.run.dir"
        )


class RunFolderCheck(Callback):
    """A Hydra callback (conf/hydra/default.yaml): the run folder is made and checked before Hydra
    makes it and opens its log there, where a failure would be Hydra's traceback."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        self.check(config, "hydra.run.dir")

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        self.check(config, "hydra.sweep.dir")

    @staticmethod
    def check(config: DictConfig, key: str) -> None:
        import sys

        from hydra.core.hydra_config import HydraConfig

        from sparsecraft.errors import OutputError, error_line

        HydraConfig.instance().set_config(config)  # the folder's name interpolates ${hydra:...}
        try:
            make_run_folder(Path(OmegaConf.select(config, key)))
        except OutputError as error:
            # Hydra turns a callback's exception into a warning and goes on to fail: exit here instead.
            print(error_line(error), file=sys.stderr)
            raise SystemExit(2) from error
