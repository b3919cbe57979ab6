"""The build step that packs the pages' npm dependencies into the wheel (#14, item 9).

Everything else about the package is in pyproject.toml. A built wheel (`pip wheel .`) holds,
under vrmi/web/vendor/NAME/, the files of node_modules/NAME that the pages load: the modules
they import (three.js, its addons, IWER), what those import in turn, and the folders they
name by path (three's Draco decoder, MediaPipe Hands); and each package's LICENSE. The server serves them from
there (streaming/server.py, find_node_package), so an installed wheel needs no checkout.

node_modules comes from `npm ci` in the checkout, or $VRMI_NODE_MODULES (for a build from an
sdist, which carries none). An editable install copies nothing: it runs from the checkout,
whose node_modules the server finds at run time.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent
PAGES = HERE / "src" / "vrmi" / "web"
# The URL prefix the server serves each package at (streaming/server.py, clinic/device_api.py)
# -> its npm name.
SERVED = {"/three/": "three", "/iwer/": "iwer", "/mediapipe/": "@mediapipe/hands", "/three-mesh-ui/": "three-mesh-ui"}
# Bare specifiers the pages' import map resolves (web/index.html) -> file under node_modules.
BARE = {"three": "three/build/three.module.js", "three/addons/": "three/examples/jsm/",
        "three-mesh-ui": "three-mesh-ui/build/three-mesh-ui.module.js"}
_IMPORT = re.compile(r"""(?:\bfrom|\bimport)\s*\(?\s*(['"])([^'"\n]+)\1""")
_PATH = re.compile(r"""(['"])((?:""" + "|".join(map(re.escape, SERVED)) + r""")[^'"\n]*)\1""")


def _to_module(specifier: str) -> str | None:
    """'three/addons/x.js', 'three', '/three/build/x.js' -> 'three/examples/jsm/x.js' (relative
    to node_modules); None for what is no npm package's (the pages' own modules)."""
    for prefix, target in BARE.items():
        if specifier == prefix or (prefix.endswith("/") and specifier.startswith(prefix)):
            return target + specifier[len(prefix):]
    for prefix, name in SERVED.items():
        if specifier.startswith(prefix):
            return f"{name}/{specifier[len(prefix):]}"
    return None


def needed_files(node_modules: Path) -> set[str]:
    """Paths under node_modules that the pages load, directly or through an import."""
    # (path under node_modules, whether to follow its imports): a folder named by path is
    # copied whole and not read (a decoder's wasm and its glue, loaded as plain scripts).
    wanted = [(f"{name}/LICENSE", False) for name in SERVED.values()
              if (node_modules / name / "LICENSE").is_file()]
    for page in sorted(PAGES.rglob("*.js")):
        if "vendor" not in page.relative_to(PAGES).parts:
            text = page.read_text(encoding="utf-8")
            specifiers = [m.group(2) for m in (*_IMPORT.finditer(text), *_PATH.finditer(text))]
            # a module is read for its imports; a font, an image or a wasm is copied as it is
            wanted += [(t, t.endswith(".js")) for t in map(_to_module, specifiers) if t]
    found: set[str] = set()
    while wanted:
        item, follow = wanted.pop()
        path = node_modules / item
        if item.endswith("/"):
            wanted += [(str(p.relative_to(node_modules)), False) for p in path.rglob("*") if p.is_file()]
            continue
        if item in found:
            continue
        if not path.is_file():
            raise SystemExit(f"vrmi build: {path}: not found (run `npm ci`, or set VRMI_NODE_MODULES)")
        found.add(item)
        for m in _IMPORT.finditer(path.read_text(encoding="utf-8")) if follow else ():
            spec = m.group(2)
            if spec.startswith("."):
                wanted.append((os.path.normpath(os.path.join(os.path.dirname(item), spec)), True))
            elif spec in BARE:
                wanted.append((BARE[spec], True))
    return found


class BuildWithVendor(build_py):
    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        node_modules = Path(os.environ.get("VRMI_NODE_MODULES") or HERE / "node_modules")
        vendor = Path(self.build_lib) / "vrmi" / "web" / "vendor"
        shutil.rmtree(vendor, ignore_errors=True)
        for item in sorted(needed_files(node_modules)):
            (vendor / item).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(node_modules / item, vendor / item)


setup(cmdclass={"build_py": BuildWithVendor})
