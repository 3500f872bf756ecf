"""PrEditor3D for Blender: edit the selected faces of a mesh, get the result as a new object beside it.

In Edit Mode select faces (or name a vertex group: faces whose vertices all weigh > 0.5 in it), open the
sidebar's PrEditor3D tab, give a source and target prompt (MVDream, where its weights exist) or a folder
of 4 edited views, and press Edit. The add-on exports the object as a GLB (its world transform applied
by the exporter's node), writes the selection as face centroids in glTF's frame (the exporter
reorders triangles, so indices would not survive), runs the pipeline — in Blender's own Python when
``preditor3d`` is importable there, else the ``preditor3d`` command in a subprocess, polled from a
timer with the elapsed time in the status bar — and imports the edited GLB as one new object, beside the
original (which is never changed). This file is shipped inside the ``preditor3d`` Python package and
zipped into a Blender extension by ``preditor3d blender-addon --out preditor3d_blender.zip``; it must
import nothing but ``bpy`` and the standard library at load time.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import tempfile
import threading
import time

import bpy
from bpy.props import BoolProperty, IntProperty, StringProperty

bl_info = {  # read by Blender < 4.2 (legacy add-ons); 4.2+ reads blender_manifest.toml
    "name": "PrEditor3D",
    "author": "preditor3d",
    "version": (0, 1, 0),
    "blender": (4, 2, 0),
    "location": "View3D > Sidebar > PrEditor3D",
    "description": "Precise local edits of a mesh from selected faces (PrEditor3D)",
    "category": "Mesh",
}

RESULT_SUFFIX = ".preditor3d"


# ------------------------------------------------------------------------------------------ selection
def selected_triangles(obj, vertex_group: str = "") -> list[list[float]]:
    """Centroids, in glTF's Y-up world frame, of the loop triangles of the selected faces (or of the faces
    whose vertices all weigh > 0.5 in ``vertex_group``)."""
    if obj.mode == "EDIT":
        obj.update_from_editmode()
    mesh = obj.data
    if vertex_group:
        group = obj.vertex_groups.get(vertex_group)
        if group is None:
            raise ValueError(f"{obj.name} has no vertex group {vertex_group!r}")
        weight = {}
        for v in mesh.vertices:
            for g in v.groups:
                if g.group == group.index:
                    weight[v.index] = g.weight
        chosen = {p.index for p in mesh.polygons if all(weight.get(i, 0.0) > 0.5 for i in p.vertices)}
    else:
        chosen = {p.index for p in mesh.polygons if p.select}
    if not chosen:
        raise ValueError("select the faces to edit first (Edit Mode, face select), or name a vertex group")
    mesh.calc_loop_triangles()
    mw = obj.matrix_world
    out = []
    for tri in mesh.loop_triangles:
        if tri.polygon_index in chosen:
            c = sum((mw @ mesh.vertices[i].co for i in tri.vertices), start=mw.translation * 0) / 3.0
            out.append([c.x, c.z, -c.y])  # Blender Z-up → glTF Y-up (the exporter's conversion)
    return out


def export_object(context, obj, path: str) -> None:
    """``obj`` alone as a GLB (modifiers not applied: the selection refers to its own faces)."""
    previous = [o for o in context.selected_objects]
    active = context.view_layer.objects.active
    mode = obj.mode
    if mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    try:
        bpy.ops.object.select_all(action="DESELECT")
        obj.select_set(True)
        context.view_layer.objects.active = obj
        bpy.ops.export_scene.gltf(filepath=path, use_selection=True, export_format="GLB", export_apply=False,
                                  export_yup=True)
    finally:
        bpy.ops.object.select_all(action="DESELECT")
        for o in previous:
            o.select_set(True)
        context.view_layer.objects.active = active
        if mode != "OBJECT":
            bpy.ops.object.mode_set(mode=mode)


def import_result(context, path: str, original, offset: bool):
    """Import the edited GLB as one new object named after ``original``, beside it when ``offset``."""
    mode = original.mode
    if mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    before = set(bpy.data.objects)
    bpy.ops.import_scene.gltf(filepath=path)
    new = [o for o in bpy.data.objects if o not in before]
    meshes = [o for o in new if o.type == "MESH"]
    if not meshes:
        raise RuntimeError(f"the result {path} holds no mesh")
    for o in new:  # bake the importer's parent empties into the meshes, then drop them
        if o.type == "MESH" and o.parent is not None:
            mw = o.matrix_world.copy()
            o.parent = None
            o.matrix_world = mw
    for o in new:
        if o.type != "MESH":
            bpy.data.objects.remove(o, do_unlink=True)
    bpy.ops.object.select_all(action="DESELECT")
    for o in meshes:
        o.select_set(True)
    context.view_layer.objects.active = meshes[0]
    if len(meshes) > 1:
        bpy.ops.object.join()
    result = context.view_layer.objects.active
    result.name = original.name + RESULT_SUFFIX
    if offset:
        result.location.x += 1.1 * max(original.dimensions.x, 1e-3)
    return result


# ------------------------------------------------------------------------------------------ running
def edit_arguments(settings, mesh: str, selection: str, out: str) -> list[str]:
    """The ``preditor3d edit`` arguments for the panel's settings."""
    args = ["edit", mesh, "--faces", selection, "--out", out, "--resolution", str(settings.resolution),
            "--mask-dilation", str(settings.mask_dilation), "--quiet", "--force"]
    if settings.edited_views:
        args += ["--edited-views", bpy.path.abspath(settings.edited_views)]
    if settings.source and settings.target:
        args += ["--source", settings.source, "--target", settings.target]
    if settings.weights:
        args += ["--weights", bpy.path.abspath(settings.weights)]
    return args


def in_process_runner():
    """preditor3d's add-on bridge when Blender's Python can import it, else None."""
    try:
        from preditor3d.blender import bridge
    except ImportError:
        return None
    return bridge


class PREDITOR3D_Settings(bpy.types.PropertyGroup):
    source: StringProperty(name="Source", description="Prompt describing the object, e.g. 'a doll'")
    target: StringProperty(name="Target", description="Prompt describing the result, e.g. 'a dog'")
    edited_views: StringProperty(name="Edited views", subtype="DIR_PATH",
                                 description="Folder of 4 edited views (view_0.png … view_3.png) instead of prompts")
    weights: StringProperty(name="MVDream weights", subtype="DIR_PATH",
                            description="Folder with ashawkey/mvdream-sd2.1-diffusers (for prompts)")
    vertex_group: StringProperty(name="Vertex group", description="Use this group's faces instead of the selection")
    resolution: IntProperty(name="Resolution", default=128, min=32, max=512, description="Voxel grid resolution")
    mask_dilation: IntProperty(name="Mask dilation", default=2, min=0, max=64,
                               description="Grow the selection's projected masks by this many pixels")
    command: StringProperty(name="Command", default="preditor3d",
                            description="The preditor3d command, used when Blender's Python cannot import it")
    in_process: BoolProperty(name="Run in Blender", default=True,
                             description="Run inside Blender's Python when preditor3d is importable there")
    offset: BoolProperty(name="Place beside", default=True, description="Move the result beside the original")


class PREDITOR3D_OT_edit(bpy.types.Operator):
    """Edit the selected faces with PrEditor3D; the result is imported as a new object"""

    bl_idname = "preditor3d.edit"
    bl_label = "Edit selected faces"
    bl_options = {"REGISTER"}  # noqa: RUF012 - Blender reads a class attribute

    _timer = None
    _proc = None
    _thread = None
    _outcome = None
    _started = 0.0

    @classmethod
    def poll(cls, context):
        obj = context.active_object
        return obj is not None and obj.type == "MESH"

    def _prepare(self, context):
        settings = context.scene.preditor3d
        if not settings.edited_views and not (settings.source and settings.target):
            raise ValueError("give a folder of edited views, or both a source and a target prompt")
        obj = context.active_object
        self.obj_name = obj.name
        self.tmp = tempfile.mkdtemp(prefix="preditor3d-")
        self.mesh_path = os.path.join(self.tmp, "input.glb")
        self.sel_path = os.path.join(self.tmp, "selection.json")
        self.out_path = os.path.join(self.tmp, "edited.glb")
        points = selected_triangles(obj, settings.vertex_group)
        export_object(context, obj, self.mesh_path)
        with open(self.sel_path, "w", encoding="utf-8") as f:
            json.dump({"points": points}, f)
        return settings, edit_arguments(settings, self.mesh_path, self.sel_path, self.out_path)

    def _finish(self, context):
        obj = bpy.data.objects[self.obj_name]
        result = import_result(context, self.out_path, obj, context.scene.preditor3d.offset)
        context.workspace.status_text_set(None) if context.workspace else None
        self.report({"INFO"}, f"PrEditor3D: created {result.name}")
        return {"FINISHED"}

    def execute(self, context):
        try:
            settings, args = self._prepare(context)
        except (ValueError, RuntimeError) as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        bridge = in_process_runner() if settings.in_process else None
        if bridge is not None and bpy.app.background:  # no event loop: run to the end
            code, message = bridge.run(args)
            if code != 0:
                self.report({"ERROR"}, f"PrEditor3D: {message}")
                return {"CANCELLED"}
            return self._finish(context)
        if bridge is not None:  # in a worker thread (the pipeline never touches bpy); polled from a timer
            self._outcome = []
            self._thread = threading.Thread(target=lambda: self._outcome.append(bridge.run(args)), daemon=True)
            self._thread.start()
            return self._start_modal(context)
        cmd = shlex.split(settings.command) + args
        if bpy.app.background:  # no event loop: run to the end
            done = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if done.returncode != 0:
                self.report({"ERROR"}, f"PrEditor3D: {(done.stderr or done.stdout).strip().splitlines()[-1:]}")
                return {"CANCELLED"}
            return self._finish(context)
        try:
            self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        except OSError as exc:
            self.report({"ERROR"}, f"PrEditor3D: cannot run {settings.command!r} ({exc}); install preditor3d "
                                   "or set the command in the panel")
            return {"CANCELLED"}
        return self._start_modal(context)

    def _start_modal(self, context):
        self._started = time.monotonic()
        self._timer = context.window_manager.event_timer_add(0.5, window=context.window)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _poll(self):
        """(exit code or None while running, error line)."""
        if self._proc is None:
            if self._thread.is_alive():
                return None, ""
            code, message = self._outcome[0] if self._outcome else (1, "the edit stopped unexpectedly")
            return code, message
        code = self._proc.poll()
        if code in (None, 0):
            return code, ""
        err = (self._proc.stderr.read() or "").strip().splitlines()
        return code, err[-1] if err else f"exit code {code}"

    def modal(self, context, event):
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        code, message = self._poll()
        if code is None:
            if context.workspace:
                context.workspace.status_text_set(f"PrEditor3D: editing {self.obj_name}… "
                                                  f"{time.monotonic() - self._started:.0f} s")
            return {"RUNNING_MODAL"}
        context.window_manager.event_timer_remove(self._timer)
        if context.workspace:
            context.workspace.status_text_set(None)
        if code != 0:
            self.report({"ERROR"}, f"PrEditor3D: {message}")
            return {"CANCELLED"}
        return self._finish(context)


class PREDITOR3D_PT_panel(bpy.types.Panel):
    bl_label = "PrEditor3D"
    bl_idname = "PREDITOR3D_PT_panel"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "PrEditor3D"

    def draw(self, context):
        s = context.scene.preditor3d
        col = self.layout.column()
        col.label(text="Select faces in Edit Mode, then:")
        col.prop(s, "source")
        col.prop(s, "target")
        col.prop(s, "weights")
        col.separator()
        col.prop(s, "edited_views")
        col.prop(s, "vertex_group")
        col.prop(s, "resolution")
        col.prop(s, "mask_dilation")
        col.prop(s, "offset")
        col.prop(s, "in_process")
        col.prop(s, "command")
        col.operator(PREDITOR3D_OT_edit.bl_idname, icon="MOD_REMESH")


CLASSES = (PREDITOR3D_Settings, PREDITOR3D_OT_edit, PREDITOR3D_PT_panel)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.preditor3d = bpy.props.PointerProperty(type=PREDITOR3D_Settings)


def unregister():
    del bpy.types.Scene.preditor3d
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)


if __name__ == "__main__" and "bpy" in sys.modules:  # pragma: no cover - run as a script in Blender
    register()
