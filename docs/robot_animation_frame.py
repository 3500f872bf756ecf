"""Render the edited robot at rest and in one frame of one of its animations, with Blender (bpy), to show
that the patch moves with the bone that carries it: ``robot-animation-frame.png``.

Usage: python docs/robot_animation_frame.py EDITED.glb [--action Yes] [--frame 12] [--out docs/robot-animation-frame.png]
The patch (node ``preditor3d_edited_region``) is tinted red in the picture only; the file is not changed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

from PIL import Image, ImageDraw

SCRIPT = r'''
import bpy, sys, math, mathutils
path, action, frame, out, size = sys.argv[-5], sys.argv[-4], int(sys.argv[-3]), sys.argv[-2], int(sys.argv[-1])
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=path)
scene = bpy.context.scene
arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
if action != "rest":
    act = next(a for a in bpy.data.actions if a.name.split("_")[0] == action or a.name == action)
    arm.animation_data_create()
    arm.animation_data.action = act
    if hasattr(arm.animation_data, "action_slot") and act.slots:
        arm.animation_data.action_slot = next(sl for sl in act.slots if sl.target_id_type == "OBJECT")
    scene.frame_set(frame)
else:
    for o in bpy.data.objects:
        if o.animation_data:
            o.animation_data.action = None
    for b in arm.pose.bones:
        b.matrix_basis = mathutils.Matrix.Identity(4)
    scene.frame_set(0)
patch = bpy.data.objects.get("preditor3d_edited_region")
if patch is not None:
    red = bpy.data.materials.new("highlight")
    red.use_nodes = True
    bsdf = red.node_tree.nodes.get("Principled BSDF")
    bsdf.inputs["Base Color"].default_value = (0.9, 0.08, 0.05, 1)
    patch.data.materials.clear()
    patch.data.materials.append(red)
bpy.context.view_layer.update()
deps = bpy.context.evaluated_depsgraph_get()
pts = []
for o in bpy.data.objects:
    if o.type == "MESH":
        ev = o.evaluated_get(deps)
        pts += [ev.matrix_world @ mathutils.Vector(c) for c in ev.bound_box]
lo = mathutils.Vector([min(p[i] for p in pts) for i in range(3)])
hi = mathutils.Vector([max(p[i] for p in pts) for i in range(3)])
centre, ext = (lo + hi) / 2, max(hi - lo)
cam_data = bpy.data.cameras.new("cam")
cam_data.type = "ORTHO"
cam_data.ortho_scale = 1.15 * ext
cam = bpy.data.objects.new("cam", cam_data)
scene.collection.objects.link(cam)
d = mathutils.Vector((0.55, -1.0, 0.25)).normalized()
cam.location = centre + 3 * ext * d
cam.rotation_euler = (-d).to_track_quat("-Z", "Y").to_euler()
scene.camera = cam
sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
sun.data.energy = 4.0
sun.rotation_euler = (math.radians(40), math.radians(10), math.radians(30))
scene.collection.objects.link(sun)
world = bpy.data.worlds.new("w"); scene.world = world; world.use_nodes = True
world.node_tree.nodes["Background"].inputs[0].default_value = (1, 1, 1, 1)
world.node_tree.nodes["Background"].inputs[1].default_value = 0.6
scene.render.resolution_x = scene.render.resolution_y = size
scene.render.engine = "CYCLES"
scene.cycles.device = "CPU"
scene.cycles.samples = 24
scene.render.film_transparent = False
scene.render.filepath = out
bpy.ops.render.render(write_still=True)
print("RENDERED", out)
'''


def render(path: Path, action: str, frame: int, out: Path, size: int) -> None:
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(path), action, str(frame), str(out), str(size)],
                          capture_output=True, text=True, timeout=900)
    if "RENDERED" not in done.stdout:
        raise SystemExit(f"Blender could not render {path.name}: {done.stderr.strip().splitlines()[-1:]}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("glb", type=Path)
    ap.add_argument("--action", default="Yes")
    ap.add_argument("--frame", type=int, default=12)
    ap.add_argument("--size", type=int, default=480)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "robot-animation-frame.png")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        a, b = Path(tmp) / "rest.png", Path(tmp) / "frame.png"
        render(args.glb, "rest", 0, a, args.size)
        render(args.glb, args.action, args.frame, b, args.size)
        left, right = Image.open(a).convert("RGB"), Image.open(b).convert("RGB")
        pic = Image.new("RGB", (left.width + right.width, left.height + 28), "white")
        pic.paste(left, (0, 28))
        pic.paste(right, (left.width, 28))
        draw = ImageDraw.Draw(pic)
        draw.text((8, 8), "rest pose", fill="black")
        draw.text((left.width + 8, 8), f"animation '{args.action}', frame {args.frame} (patch in red)", fill="black")
        pic.save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
