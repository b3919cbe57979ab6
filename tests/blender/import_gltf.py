"""Run inside Blender: import a glTF file and print what came in, as one JSON line."""
import numpy

if not hasattr(numpy, "bool"):  # Debian's Blender 3.4 importer predates numpy 1.24
    numpy.bool = bool
import json
import sys

import bpy

path = sys.argv[sys.argv.index("--") + 1]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=path)
meshes = [o for o in bpy.data.objects if o.type == "MESH"]
arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
print("VRMI_RESULT " + json.dumps({
    "meshes": len(meshes), "vertices": [len(m.data.vertices) for m in meshes],
    "armatures": len(arms), "bones": [len(a.data.bones) for a in arms],
    "actions": [(a.name, list(a.frame_range)) for a in bpy.data.actions],
    "images": [(i.name, list(i.size)) for i in bpy.data.images],
    "skinned": [any(mod.type == "ARMATURE" for mod in m.modifiers) for m in meshes],
}))
