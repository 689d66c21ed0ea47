"""Identified-model file (JSON): what identification hands to the controllers.

Layout (format "hil-identified-model", format_version 1)::

    {
      "format": "hil-identified-model",
      "format_version": 1,
      "urdf": {"path": "<URDF path relative to this file's directory>", "sha256": "<hex>"},
      "joints": ["joint1", ...],
      "links": ["link1", ...],
      "base_parameters": [{"name": "joint1.armature", "value": 0.265,
                           "combination": {"joint1.armature": 1.0, "link1.Izz": 1.0, ...},
                           "std": 2.0e-4 | null, "weak": false}, ...],
      "standard_parameters": {"link1.m": 2.38, ..., "joint6.fo": 0.01},   # 15 per joint
      "armature": [...],                                                  # = standard "<joint>.armature"
      "friction": {"fv1": [...], "fv2": [...], "fc": [...], "fo": [...], "sign_velocity_rad_s": 0.01},
      "fit": {...},                     # IdentificationResult.fit_summary(): cond, NRMSE, σ, violations
      "validation_nrmse": [...] | null,
      "created_by": "...", "created_utc": "..."
    }

The model is rebuilt from the URDF (kinematics, gravity) + ``standard_parameters`` (inertias via
``pin.Inertia.FromDynamicParameters``, armature) + ``friction``; the base-parameter block is
documentation (and is checked against the standard parameters on load). Floats are written with
Python's shortest round-trip repr, so save → load reproduces the parameters bit for bit.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from hilbase.urdf import build_pinocchio_model

from .friction import FrictionModel
from .regressor import (
    FRICTION_FIELDS,
    joint_names,
    link_names,
    pin_model_with_parameters,
    standard_parameter_names,
)

if TYPE_CHECKING:  # identification pulls in scipy.signal: 3 s of import for every hil run
    from .identification import IdentificationResult

__all__ = ["FORMAT", "FORMAT_VERSION", "save_model_file", "load_model_file", "read_model_file", "file_sha256"]

FORMAT = "hil-identified-model"
FORMAT_VERSION = 1


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 16), b""):
            h.update(chunk)
    return h.hexdigest()


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def save_model_file(
    path: str | os.PathLike, result: IdentificationResult, urdf_path: str | os.PathLike
) -> dict:
    """Write ``result`` as a model file at ``path`` (atomically); returns the written document."""
    path = Path(path)
    urdf_path = Path(urdf_path)
    if not urdf_path.is_file():
        raise FileNotFoundError(f"URDF {urdf_path} not found")
    pm = build_pinocchio_model(urdf_path)
    if joint_names(pm) != result.joint_names:
        raise ValueError(f"URDF {urdf_path} has joints {joint_names(pm)}, the result {result.joint_names}")
    rel = os.path.relpath(urdf_path.resolve(), path.resolve().parent)
    base = result.base
    fr = result.friction
    doc: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "urdf": {"path": Path(rel).as_posix(), "sha256": file_sha256(urdf_path)},
        "joints": list(result.joint_names),
        "links": list(result.link_names),
        "base_parameters": [
            {
                "name": base.names[i],
                "value": float(result.base_values[i]),
                "combination": base.combination(i),
                "std": _num(result.base_std[i]),
                "weak": bool(base.weak[i]),
            }
            for i in range(base.rank)
        ],
        "standard_parameters": {k: float(v) for k, v in zip(base.standard_names, result.standard_parameters)},
        "armature": [float(x) for x in result.armature],
        "friction": {
            **{k: [float(x) for x in getattr(fr, k)] for k in FRICTION_FIELDS},
            "sign_velocity_rad_s": float(fr.sign_velocity_rad_s),
        },
        "fit": json.loads(json.dumps(result.fit_summary(), default=_json_default)),
        "validation_nrmse": None
        if result.validation_nrmse is None
        else [_num(x) for x in result.validation_nrmse],
        "created_by": f"hil controller.identification (pinocchio {pin.__version__})",
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }
    text = json.dumps(doc, indent=1, allow_nan=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text + "\n")
    os.replace(tmp, path)
    return doc


def _json_default(o):
    if isinstance(o, np.generic):
        v = o.item()
        return _num(v) if isinstance(v, float) else v
    if isinstance(o, np.ndarray):
        return [_json_default(x) if isinstance(x, np.generic) else x for x in o.tolist()]
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _err(path, msg: str) -> ValueError:
    return ValueError(f"model file {path}: {msg}")


def read_model_file(path: str | os.PathLike) -> dict:
    """Parse and check the top-level structure (format, version, required keys)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _err(path, f"not a readable JSON document ({e})") from None
    if not isinstance(doc, dict):
        raise _err(path, f"top level is {type(doc).__name__}, expected an object")
    if doc.get("format") != FORMAT:
        raise _err(path, f"'format' is {doc.get('format')!r}, expected {FORMAT!r}")
    if doc.get("format_version") != FORMAT_VERSION:
        raise _err(
            path, f"'format_version' is {doc.get('format_version')!r}, this reader supports {FORMAT_VERSION}"
        )
    for k in ("urdf", "joints", "standard_parameters", "armature", "friction"):
        if k not in doc:
            raise _err(path, f"missing key {k!r}")
    u = doc["urdf"]
    if not isinstance(u, dict) or not isinstance(u.get("path"), str) or not isinstance(u.get("sha256"), str):
        raise _err(path, f"'urdf' must be {{'path': str, 'sha256': str}}, got {u!r}")
    return doc


def _float(path, key: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise _err(path, f"{key} = {v!r} is not a finite number")
    return float(v)


def _float_list(path, key: str, v, n: int) -> np.ndarray:
    if not isinstance(v, list) or len(v) != n:
        raise _err(path, f"{key} must be a list of {n} numbers, got {v!r}")
    return np.array([_float(path, f"{key}[{i}]", x) for i, x in enumerate(v)])


def load_model_file(path: str | os.PathLike, urdf_path: str | os.PathLike | None = None):
    """RigidBodyModel from a model file. The URDF is ``urdf_path`` or the file's recorded relative
    path; its SHA-256 must match the recorded one. Raises ValueError naming the offending key."""
    from .model import RigidBodyModel

    path = Path(path)
    doc = read_model_file(path)
    up = Path(urdf_path) if urdf_path is not None else (path.resolve().parent / doc["urdf"]["path"])
    if not up.is_file():
        raise _err(
            path,
            f"URDF {str(up)!r} (from {'urdf_path argument' if urdf_path is not None else 'urdf.path'}) not found",
        )
    digest = file_sha256(up)
    if digest != doc["urdf"]["sha256"]:
        raise _err(
            path,
            f"urdf.sha256 is {doc['urdf']['sha256']!r} but {up} hashes to {digest!r}: "
            "the model was identified on a different URDF",
        )
    pm = build_pinocchio_model(up)
    n = pm.nv
    jn = joint_names(pm)
    if doc["joints"] != jn:
        raise _err(path, f"'joints' is {doc['joints']!r}, the URDF has {jn!r}")
    if "links" in doc and doc["links"] != link_names(pm):
        raise _err(path, f"'links' is {doc['links']!r}, the URDF has {link_names(pm)!r}")
    sp = doc["standard_parameters"]
    if not isinstance(sp, dict):
        raise _err(path, "'standard_parameters' must be an object name → value")
    names = standard_parameter_names(pm)
    missing = [k for k in names if k not in sp]
    extra = [k for k in sp if k not in set(names)]
    if missing or extra:
        raise _err(path, f"standard_parameters: missing {missing}, unexpected {extra}")
    pi_s = np.array([_float(path, f"standard_parameters[{k!r}]", sp[k]) for k in names])
    arm = _float_list(path, "armature", doc["armature"], n)
    fr_doc = doc["friction"]
    if not isinstance(fr_doc, dict):
        raise _err(path, "'friction' must be an object")
    fr_vals = {}
    for k in FRICTION_FIELDS:
        if k not in fr_doc:
            raise _err(path, f"missing key 'friction.{k}'")
        fr_vals[k] = _float_list(path, f"friction.{k}", fr_doc[k], n)
    sv = _float(path, "friction.sign_velocity_rad_s", fr_doc.get("sign_velocity_rad_s", 0.0))
    if sv < 0:
        raise _err(path, f"friction.sign_velocity_rad_s = {sv} must be >= 0")
    # the redundant blocks must agree with standard_parameters
    for j in range(n):
        if arm[j] != sp[f"{jn[j]}.armature"]:
            raise _err(
                path,
                f"armature[{j}] = {float(arm[j])!r} differs from standard_parameters['{jn[j]}.armature'] = "
                f"{sp[f'{jn[j]}.armature']!r}",
            )
        for k in FRICTION_FIELDS:
            if fr_vals[k][j] != sp[f"{jn[j]}.{k}"]:
                raise _err(
                    path,
                    f"friction.{k}[{j}] = {float(fr_vals[k][j])!r} differs from "
                    f"standard_parameters['{jn[j]}.{k}'] = {sp[f'{jn[j]}.{k}']!r}",
                )
    for i, bp in enumerate(doc.get("base_parameters", [])):
        try:
            comb = bp["combination"]
            val = sum(float(c) * sp[k] for k, c in comb.items())
            ref = float(bp["value"])
        except (KeyError, TypeError, AttributeError, ValueError) as e:
            raise _err(path, f"base_parameters[{i}] is malformed ({e!r})") from None
        scale = sum(abs(float(c) * sp[k]) for k, c in comb.items()) + abs(ref)
        if abs(val - ref) > 1e-9 * max(scale, 1e-300):
            raise _err(
                path,
                f"base_parameters[{i}] ({bp.get('name')!r}) value {ref!r} does not match its "
                f"combination of standard_parameters ({val!r})",
            )
    try:
        model = pin_model_with_parameters(pm, pi_s)
    except ValueError as e:
        raise _err(path, str(e)) from None
    return RigidBodyModel(
        model, FrictionModel(fr_vals["fv1"], fr_vals["fv2"], fr_vals["fc"], fr_vals["fo"], sv)
    )
