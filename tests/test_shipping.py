"""Shipping the server (#14, item 9): a built wheel serves the pages with no checkout beside
it (the pages' npm dependencies packed in by setup.py), and says its licence."""

from __future__ import annotations

import contextlib
import functools
import http.server
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import tomllib
import uuid
import zipfile
from collections.abc import Iterator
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
# What the patient's page loads (web/patient/detector.js), where it is there.
if (ROOT / "src/vrmi/web/patient/detector.js").is_file():
    PAGE_NEEDS += ["@mediapipe/hands/hands.js", "@mediapipe/hands/hands_solution_simd_wasm_bin.wasm",
                   "@mediapipe/hands/hand_landmark_full.tflite", "@mediapipe/hands/hands.binarypb"]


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
    # Only what the pages load, not whole packages (three's examples alone are over 10 MB).
    for unused in ("three/examples/jsm/loaders/KTX2Loader.js", "three/build/three.webgpu.js",
                   "three/src/Three.js", "iwer/build/iwer.js"):
        assert VENDOR + unused not in names, unused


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
            url = "/" + item.replace("@mediapipe/hands/", "mediapipe/")
            status, headers, body, _ = vrmi_serve.get(served.port, url)
            assert status == 200, item
            assert body == (site / VENDOR / item).read_bytes(), item
        # Nothing of the package beyond what the pages load.
        assert vrmi_serve.get(served.port, "/three/build/three.webgpu.js")[0] == 404
    finally:
        served.stop()


def _serve_options() -> set[str]:
    shown = subprocess.run([sys.executable, "-m", "vrmi.cli", "serve", "--help"], capture_output=True,
                           text=True, check=True, timeout=60).stdout
    return set(re.findall(r"--[a-z][a-z-]+", shown))


def test_the_container_files_name_what_is_there():
    """What can be checked with no container engine: the Dockerfile copies files that exist
    (dist/ is where the guide, docs/operator.md, builds the wheel), runs as a user of its
    own, and it and compose.yaml pass only options vrmi serve has, with the services the
    guide describes."""
    dockerfile = (ROOT / "Dockerfile").read_text()
    for line in re.findall(r"^COPY (.+)$", dockerfile, re.M):
        for source in line.split()[:-1]:
            assert source == "dist/" or (ROOT / source).is_file(), source
    cmd = json.loads(re.search(r"^CMD (\[.*\])$", dockerfile, re.M).group(1))
    assert re.search(r"^USER (?!root)\w+$", dockerfile, re.M) and "/api/health" in dockerfile
    yaml = pytest.importorskip("yaml")
    compose = yaml.safe_load((ROOT / "compose.yaml").read_text())
    assert set(compose["services"]) == {"vrmi", "postgres", "nats"}
    command = compose["services"]["vrmi"]["command"]
    assert any(c.startswith("--database=postgresql://") for c in command)
    assert "--broker=nats://nats:4222" in command
    assert compose["services"]["postgres"]["image"].startswith("postgres:15")
    known = _serve_options()
    for option in [c.split("=")[0] for c in cmd + command if c.startswith("--")]:
        assert option in known, f"vrmi serve has no {option}"


def _engine() -> str:
    """The docker client, once its engine answers; else the test skips saying why."""
    docker = shutil.which("docker")
    if docker is None:
        pytest.skip("no container engine: no docker client on PATH")
    info = subprocess.run([docker, "info", "--format", "{{.ServerVersion}}"], capture_output=True,
                          text=True, timeout=60)
    if info.returncode != 0:
        pytest.skip(f"no container engine: {(info.stderr.strip().splitlines() or ['?'])[-1]}")
    return docker


@contextlib.contextmanager
def _wheelhouse(wheel: Path, folder: Path) -> Iterator[str]:
    """The wheel's dependencies as this machine's pip finds them, served on loopback, so the
    image's build needs no index of its own."""
    subprocess.run([sys.executable, "-m", "pip", "download", "-q", "-d", str(folder), "-c",
                    str(ROOT / "constraints.txt"), str(wheel)], check=True, timeout=900)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()


def test_the_image_builds_runs_as_its_own_user_and_is_healthy(request, tmp_path):
    """VRMI_DOCKER_BASE names another base image (one built from Debian's archive where no
    image registry can be reached)."""
    docker = _engine()
    base = os.environ.get("VRMI_DOCKER_BASE", "debian:bookworm-slim")
    run = functools.partial(subprocess.run, capture_output=True, text=True)
    if run([docker, "image", "inspect", base]).returncode:
        pulled = run([docker, "pull", base], timeout=300)
        if pulled.returncode:
            pytest.skip(f"the base image {base} is not here and cannot be pulled: {pulled.stderr.strip()}")
    wheel = request.getfixturevalue("wheel")  # built only once an engine can use it
    context = tmp_path / "context"
    (context / "dist").mkdir(parents=True)
    for name in ("Dockerfile", ".dockerignore", "constraints.txt"):  # as in a checkout, less its bulk
        shutil.copyfile(ROOT / name, context / name)
    shutil.copyfile(wheel, context / "dist" / wheel.name)
    tag = f"vrmi-test:{uuid.uuid4().hex[:12]}"
    with _wheelhouse(wheel, tmp_path / "wheels") as wheels:
        build = run([docker, "build", "--network", "host", "-t", tag, "--build-arg", f"BASE={base}",
                     "--build-arg", f"PIP_FIND_LINKS={wheels}", "--build-arg", "PIP_NO_INDEX=1",
                     str(context)], timeout=1800)
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    # No network: the health check runs inside the container, so nothing listens outside it.
    started = run([docker, "run", "-d", "--network", "none", tag], timeout=120)
    assert started.returncode == 0, started.stderr
    container = started.stdout.strip()
    try:
        deadline, health = time.monotonic() + 300, ""
        while health != "healthy" and time.monotonic() < deadline:
            time.sleep(3)
            state = run([docker, "inspect", "--format", "{{.State.Health.Status}}", container])
            health = state.stdout.strip()
        logs = run([docker, "logs", container])
        assert health == "healthy", logs.stdout[-2000:] + logs.stderr[-2000:]
        assert "certificate sha256: " in logs.stdout
        assert run([docker, "exec", container, "id", "-u"]).stdout.strip() == "10001"
        page = run([docker, "exec", container, "python", "-c",
                    "import ssl, urllib.request as u; print(u.urlopen('https://127.0.0.1:8443/three/build/"
                    "three.module.js', context=ssl._create_unverified_context()).status)"])
        assert page.stdout.strip() == "200", page.stderr
    finally:
        run([docker, "rm", "-f", "-v", container], timeout=120)
        run([docker, "rmi", "-f", tag], timeout=120)
