"""Shipping the server (#14, item 9): a built wheel serves the pages with no checkout beside
it (the pages' npm dependencies packed in by setup.py), and says its licence."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

from services import vrmi_serve

ROOT = Path(__file__).resolve().parents[1]
VENDOR = "vrmi/web/vendor/"
# What the doctor's page loads today, and what those files import in turn.
PAGE_NEEDS = ["three/build/three.module.js", "three/build/three.core.js",
              "three/examples/jsm/loaders/GLTFLoader.js", "three/examples/jsm/utils/BufferGeometryUtils.js",
              "three/examples/jsm/loaders/DRACOLoader.js", "three/examples/jsm/libs/draco/draco_decoder.wasm",
              "three/examples/jsm/controls/OrbitControls.js", "three/examples/jsm/webxr/VRButton.js",
              "iwer/build/iwer.module.js", "three/LICENSE", "iwer/LICENSE"]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    if not (ROOT / "node_modules" / "three").is_dir():
        pytest.skip("node_modules absent: the wheel packs the pages' npm dependencies (npm ci)")
    out = tmp_path_factory.mktemp("wheel")
    # No build isolation: the build needs nothing beyond setuptools, already installed, offline.
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    str(ROOT), "-w", str(out)], check=True, timeout=300, cwd=out)
    (built,) = out.glob("vrmi-*.whl")
    return built


def test_the_licence_file_is_the_declared_one():
    text = (ROOT / "LICENSE").read_text()
    assert text.split()[:4] == ["Apache", "License", "Version", "2.0,"]
    assert "END OF TERMS AND CONDITIONS" in text and "APPENDIX" in text
    assert tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["license"] == "Apache-2.0"


def test_the_wheel_carries_the_pages_npm_files_and_the_licence(wheel):
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        for item in PAGE_NEEDS:
            assert VENDOR + item in names, item
            assert z.read(VENDOR + item) == (ROOT / "node_modules" / item).read_bytes(), item
        (licence,) = [n for n in names if n.endswith(".dist-info/licenses/LICENSE")]
        assert z.read(licence) == (ROOT / "LICENSE").read_bytes()
    vendored = [n for n in names if n.startswith(VENDOR)]
    # Only what the pages load: three's whole examples folder alone is over 10 MB.
    assert sum(z.getinfo(n).file_size for n in vendored) < 8 << 20, len(vendored)
    assert not any("/src/" in n or n.endswith(".d.ts") for n in vendored)


def test_an_installed_wheel_serves_the_page_and_its_modules_without_a_checkout(wheel, tmp_path):
    """The wheel installed alone into a folder (its dependencies are this interpreter's), run
    from a folder with no node_modules anywhere above it."""
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-index",
                    "--target", str(site), str(wheel)], check=True, timeout=120)
    env = {"PYTHONPATH": str(site), "VRMI_THREE_DIR": "", "VRMI_IWER_DIR": ""}
    where = subprocess.run([sys.executable, "-c", "import vrmi; print(vrmi.__file__)"], env=env,
                           capture_output=True, text=True, check=True, cwd=tmp_path).stdout
    assert Path(where.strip()).is_relative_to(site)
    served = vrmi_serve.start(sys.executable, tmp_path, env=env)
    try:
        status, headers, page, _ = vrmi_serve.get(served.port, "/")
        assert status == 200 and b'"/three/build/three.module.js"' in page
        for item in PAGE_NEEDS:
            if item.endswith("LICENSE"):
                continue
            status, headers, body, _ = vrmi_serve.get(served.port, "/" + item)
            assert status == 200, item
            assert body == (site / VENDOR / item).read_bytes(), item
        # Nothing of the package beyond what the pages load.
        assert vrmi_serve.get(served.port, "/three/build/three.webgpu.js")[0] == 404
    finally:
        served.stop()
