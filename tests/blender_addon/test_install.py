"""The extension zip: built by blender_addon.build, passed by Blender's validator, installed and enabled (DESIGN 2)."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from addon_helpers import REPOSITORY_ROOT

pytestmark = pytest.mark.blender
pytest.importorskip("bpy")

# Runs under a temporary HOME: install the zip, enable it, then import and run the bundled onnxruntime.
INSTALL_AND_RUN = """
import json, sys
from pathlib import Path
import bpy, addon_utils
zip_path, home, model = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
result = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
enabled = [a.module for a in bpy.context.preferences.addons]
operators = sorted(n for n in dir(bpy.types) if n.startswith("REAL2SIM_OT_"))
panels = sorted(n for n in dir(bpy.types) if n.startswith("REAL2SIM_PT_"))
site = next(p.parents[1] for p in home.rglob("extensions/.local/lib/python3.11/site-packages/onnxruntime/__init__.py"))
sys.path.insert(0, str(site))  # the bundled wheels first, before any onnxruntime of this Python
import onnxruntime, real2sim
from onnx_export.runtime import BranchCompleter
module = "bl_ext.user_default.real2sim_branches"
prefs = bpy.context.preferences.addons[module].preferences
out = {"result": sorted(result), "enabled": enabled, "operators": operators, "panels": panels,
       "preferences": [type(prefs).bl_idname, prefs.threads, prefs.default_model_path],
       "onnxruntime": onnxruntime.__file__, "real2sim": real2sim.__file__, "site": str(site)}
if model:
    import numpy as np
    rng = np.random.default_rng(0)
    completed = BranchCompleter(model, threads=1).complete(rng.normal(size=(300, 3)) * [0.01, 0.01, 0.2])
    out["dense"] = list(completed.dense.shape)
out["loaded"] = sorted({m.split(".")[0] for m in sys.modules} & {"flatbuffers", "google", "packaging", "sympy",
                                                                  "coloredlogs", "torch"})
print(json.dumps(out), flush=True)
import os
os._exit(0)  # bpy 4.2's module crashes at exit (SIGSEGV) after bl_pkg's property callbacks; the results are out
"""


@pytest.fixture(scope="session")
def wheel_cache(tmp_path_factory) -> Path:
    """The download cache of the build: REAL2SIM_WHEEL_CACHE, or a folder of this session."""
    return Path(os.environ.get("REAL2SIM_WHEEL_CACHE") or tmp_path_factory.mktemp("wheels"))


@pytest.fixture(scope="session")
def linux_zip(tmp_path_factory, wheel_cache) -> Path:
    """The linux-x64 zip, built once per session."""
    out = tmp_path_factory.mktemp("extension")
    done = subprocess.run([sys.executable, "-m", "blender_addon.build", "--out", str(out), "--platform", "linux-x64",
                           "--cache", str(wheel_cache)], cwd=REPOSITORY_ROOT, capture_output=True, text=True,
                          timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    zips = sorted(out.glob("*.zip"))
    assert [z.name for z in zips] == ["real2sim_branches-0.1.0-linux_x64.zip"]
    return zips[0]


def test_the_zip_holds_the_addon_the_manifest_the_wheels_and_the_bundled_model_but_no_numpy(linux_zip):
    import real2sim

    with zipfile.ZipFile(linux_zip) as archive:
        names = archive.namelist()
        manifest = tomllib.loads(archive.read("blender_manifest.toml").decode())
        project_wheel = next(n for n in names if n.startswith("wheels/real2sim_branches-"))
        with zipfile.ZipFile(io.BytesIO(archive.read(project_wheel))) as wheel:
            model = wheel.read("onnx_export/models/branch_completion.onnx")
    assert manifest["version"] == real2sim.__version__ and manifest["blender_version_min"] == "4.2.0"
    assert manifest["license"] == ["SPDX:GPL-3.0-or-later"] and "files" in manifest["permissions"]
    assert manifest["build"]["generated"]["platforms"] == ["linux-x64"]
    wheels = sorted(Path(w).name.split("-")[0] for w in manifest["build"]["generated"]["wheels"])
    assert wheels == ["embreex", "onnxruntime", "real2sim_branches", "trimesh"]
    assert all(f"wheels/{Path(w).name}" in names for w in manifest["build"]["generated"]["wheels"])
    assert not any("numpy" in n.lower() for n in names) and len(names) == len(set(names))
    modules = {n for n in names if n.endswith(".py")}
    assert {"__init__.py", "panels.py", "properties.py", "preferences.py", "operators_tree.py"} <= modules
    assert "build.py" not in modules
    assert model == (REPOSITORY_ROOT / "onnx_export" / "models" / "branch_completion.onnx").read_bytes()


def test_blenders_validator_passes_the_zip(linux_zip):
    from blender_addon.build import validator_path

    done = subprocess.run([sys.executable, str(validator_path()), "validate", str(linux_zip)], capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stdout + done.stderr


def test_a_second_build_needs_no_index_and_a_failed_download_says_what_failed(linux_zip, wheel_cache, tmp_path,
                                                                                 monkeypatch):
    from blender_addon import build

    monkeypatch.setenv("PIP_NO_INDEX", "1")  # no package index, and no other place to find wheels
    monkeypatch.setenv("PIP_FIND_LINKS", str(tmp_path))
    cached = build.platform_wheels("linux-x64", wheel_cache)
    assert [w.name.split("-")[0] for w in cached] == list(build.BUNDLED)
    with pytest.raises(build.BuildError, match="pip download of onnxruntime, trimesh, embreex for linux-x64"):
        build.platform_wheels("linux-x64", tmp_path / "empty_cache")


def test_a_wrong_manifest_version_stops_the_build(tmp_path):
    from blender_addon import build

    manifest = tmp_path / "blender_manifest.toml"
    manifest.write_text((REPOSITORY_ROOT / "blender_manifest.toml").read_text().replace('version = "0.1.0"',
                                                                                           'version = "9.9.9"'))
    with pytest.raises(build.BuildError, match="9.9.9.*real2sim.__version__"):
        build.read_manifest(manifest)


def test_the_zip_installs_enables_and_runs_its_bundled_onnxruntime(linux_zip, tmp_path, request):
    try:
        model = str(request.getfixturevalue("tiny_models")["tiny"])
    except pytest.skip.Exception:
        model = ""  # no torch anywhere: install and import only
    home = tmp_path / "home"
    home.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(HOME=str(home), XDG_CONFIG_HOME=str(home / ".config"))
    done = subprocess.run([sys.executable, "-c", INSTALL_AND_RUN, str(linux_zip), str(home), model], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    assert out["result"] == ["FINISHED"]
    assert "bl_ext.user_default.real2sim_branches" in out["enabled"]
    assert {"REAL2SIM_OT_build_tree", "REAL2SIM_OT_scan", "REAL2SIM_OT_export_dataset", "REAL2SIM_OT_complete",
            "REAL2SIM_OT_compute_traits", "REAL2SIM_OT_apply_pruning"} <= set(out["operators"])
    assert len(out["panels"]) == 6
    assert out["preferences"] == ["bl_ext.user_default.real2sim_branches", 0, ""]
    assert out["onnxruntime"].startswith(out["site"]) and out["real2sim"].startswith(out["site"])
    if model:
        assert out["dense"] == [512, 3]
    assert out["loaded"] == []  # onnxruntime's session needs none of its declared pure-Python dependencies
