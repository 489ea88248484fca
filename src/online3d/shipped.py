"""The models shipped inside the package, by name.

``semantic``, ``detection`` and ``instance`` name the online models in ``online3d/assets/``
(package data, found through :mod:`importlib.resources`, so they resolve the same from a
wheel, an editable install and a clone). Each shipped online model was trained with
``train.adapters_only``, so its single-view model is the same checkpoint without its adapters
(``single_view=True`` in the loaders).

This module imports nothing of the package, so the checkpoint loader can resolve names and
name the shipped models in its errors.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path


@dataclass(frozen=True)
class ShippedModel:
    """One shipped model.

    Attributes:
        name: what users type (``semantic``, ``detection``, ``instance``).
        task: the run's task (``semseg``, ``detection``, ``instance``).
        asset: its folder under ``online3d/assets`` (the training config's name).
        single_view: the paper's name of its single-view model.
        summary: one line on what it is.
    """

    name: str
    task: str
    asset: str
    single_view: str
    summary: str


SHIPPED: tuple[ShippedModel, ...] = (
    ShippedModel(
        "semantic", "semseg", "semseg_synth_online_adapters_sv120ft", "MkNet-SV",
        "per-point labels (ScanNet's 20 classes): MkNet-SV + memory-based adapters",
    ),
    ShippedModel(
        "detection", "detection", "det_synth_online_adapters_sv30ft_seed1", "FCAF3D-SV",
        "3D boxes (ScanNet's 18 object classes): FCAF3D-SV + memory-based adapters",
    ),
    ShippedModel(
        "instance", "instance", "inst_synth_online_adapters_sv3000", "TD3D-SV",
        "3D instance masks and boxes (18 classes): TD3D-SV + memory-based adapters",
    ),
)  # fmt: skip

NAMES: tuple[str, ...] = tuple(m.name for m in SHIPPED)


def assets_dir() -> Path:
    """The package's ``assets`` folder (a real folder: wheels install package data as files)."""
    return Path(str(resources.files("online3d").joinpath("assets")))


def configs_dir() -> Path:
    """The package's experiment configs (``configs/`` of a clone links to it)."""
    return Path(str(resources.files("online3d").joinpath("configs")))


def config_names() -> list[str]:
    """The names of the packaged experiment configs (``semseg_synth_sv``, ...)."""
    return sorted(p.stem for p in configs_dir().glob("*.json"))


def config_path(name_or_path: str | Path) -> Path:
    """An experiment config: a JSON file, or the name of a packaged one (``semseg_synth_sv``,
    with or without ``.json``) where no such file exists.

    Raises:
        FileNotFoundError: neither (the message lists the packaged configs).
    """
    p = Path(name_or_path)
    if p.is_file():
        return p
    packaged = configs_dir() / (p.name if p.suffix == ".json" else f"{p.name}.json")
    if packaged.is_file() and p.parent == Path("."):
        return packaged
    raise FileNotFoundError(
        f"{name_or_path}: no such config file, nor a packaged config of that name; the "
        f"packaged ones: {', '.join(config_names())} (online3d config NAME prints one)"
    )


def shipped(name: str) -> ShippedModel:
    """The entry of a shipped model.

    Raises:
        KeyError: not a shipped name (the message lists them).
    """
    for m in SHIPPED:
        if m.name == name:
            return m
    raise KeyError(f"{name!r} is not a shipped model; the shipped models are {', '.join(NAMES)}")


def shipped_path(name: str) -> Path:
    """The run folder of a shipped model (load it with ``single_view=True`` for its
    single-view model)."""
    return assets_dir() / shipped(name).asset


def describe_names() -> str:
    """``semantic, detection, instance`` with what each is, for error messages."""
    return "; ".join(f"{m.name} ({m.summary})" for m in SHIPPED)
