"""``bpy.ops.cvr.setup_compositing``: composite the CVR layer with the rendered scene.

Node setup (every node it adds is named ``CVR ...`` and tagged with the ID
property ``cvr_node``; running it again removes only those and builds them anew,
the user's other nodes are never touched)::

    Render Layers ----------------------------+--> Alpha Over / Z Combine --> output
    Image "CVR Render" (or the layer's EXR) --+
    Image "CVR Depth"  (Z Combine only, or the EXR's Depth pass)

Blender 5.x composites through ``scene.compositing_node_group`` (a
``CompositorNodeTree`` ending in a Group Output node); Blender 4.x through
``scene.node_tree`` with ``scene.use_nodes`` and a Composite node.  The output
node is the tree's own if it has one, and the new link replaces what fed it.

The layer is kept current by the render handlers (:mod:`cvr_addon.handlers`) for
every volume with *Render with Scene* on, which this operator turns on for the
visible volumes (option ``render_with_scene``), together with the scene's *Layer
Follows Scene* (volumes imported later render with the scene too, and a render that
shows no volume gets an empty layer).
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty

from . import outputs, scene_render
from ._core import core_module
from .camera_map import render_size
from .properties import COMPOSITING_ITEMS

__all__ = [
    "TAG",
    "TREE_NAME",
    "CVR_OT_setup_compositing",
    "uses_node_group",
    "compositor_tree",
    "own_nodes",
    "remove_own_nodes",
    "build",
]

TAG = "cvr_node"
TREE_NAME = "CVR Compositing"

SOURCE_ITEMS = [
    ("IMAGE", "CVR Render Image", "The images CVR Render and CVR Depth, refreshed on every render"),
    ("FILE", "OpenEXR File", "The multilayer OpenEXR file of the volume layer (Combined + Depth)"),
]


def uses_node_group(scene: bpy.types.Scene) -> bool:
    """True for Blender 5.x (``scene.compositing_node_group``), False for 4.x (``node_tree``)."""
    return hasattr(scene, "compositing_node_group")


def _ensure_group_output_socket(tree: bpy.types.NodeTree) -> None:
    for item in tree.interface.items_tree:
        if getattr(item, "in_out", None) == "OUTPUT" and item.socket_type == "NodeSocketColor":
            return
    tree.interface.new_socket(name="Image", in_out="OUTPUT", socket_type="NodeSocketColor")


def compositor_tree(scene: bpy.types.Scene) -> bpy.types.NodeTree:
    """The scene's compositor node tree, created when it has none."""
    scene.render.use_compositing = True
    if uses_node_group(scene):
        tree = scene.compositing_node_group
        if tree is None:
            tree = bpy.data.node_groups.new(TREE_NAME, "CompositorNodeTree")
            scene.compositing_node_group = tree
        _ensure_group_output_socket(tree)
        return tree
    scene.use_nodes = True  # Blender 4.x
    return scene.node_tree


def own_nodes(tree: bpy.types.NodeTree) -> list[bpy.types.Node]:
    """The nodes this module added to ``tree``."""
    return [n for n in tree.nodes if n.get(TAG)]


def remove_own_nodes(tree: bpy.types.NodeTree) -> int:
    """Remove this module's nodes from ``tree``; returns how many."""
    mine = own_nodes(tree)
    for n in mine:
        tree.nodes.remove(n)
    return len(mine)


def _new(tree, kind: str, name: str, location: tuple[float, float]) -> bpy.types.Node:
    node = tree.nodes.new(kind)
    node[TAG] = 1
    node.name = node.label = f"CVR {name}"
    node.location = location
    return node


def _output_node(tree, group_api: bool) -> bpy.types.Node:
    kind = "NodeGroupOutput" if group_api else "CompositorNodeComposite"
    found = [n for n in tree.nodes if n.bl_idname == kind]
    active = [n for n in found if getattr(n, "is_active_output", False)]
    if active or found:
        return (active or found)[0]
    return _new(tree, kind, "Output", (900, 0))


def _socket(sockets, names: tuple[str, ...], index: int):
    for name in names:
        if name in sockets.keys():
            return sockets[name]
    return sockets[index]


def _set_input(node, names: tuple[str, ...], attr: str, value) -> None:
    """Set a node option that is an input socket in 5.x and a property in 4.x."""
    for name in names:
        if name in node.inputs.keys():
            node.inputs[name].default_value = value
            return
    if hasattr(node, attr):
        setattr(node, attr, value)


def _blank_images(scene: bpy.types.Scene) -> None:
    """Transparent CVR images of the render size, when no layer was rendered yet."""
    if bpy.data.images.get(scene_render.IMAGE_NAME) is not None:
        return
    r = scene.render
    w, h = render_size(r.resolution_x, r.resolution_y, r.resolution_percentage)
    scene_render.store_images(np.zeros((h, w, 4), np.float32), np.full((h, w), np.inf, np.float32))


def _file_image(path: Path) -> bpy.types.Image:
    if not path.is_file():
        raise core_module("errors").CvrInputError(
            f"the volume layer file {path} does not exist yet: render the volume layer first"
        )
    img = bpy.data.images.load(str(path), check_existing=True)
    img.reload()
    return img


def build(
    scene: bpy.types.Scene,
    view_layer: bpy.types.ViewLayer,
    mode: str = "ALPHA_OVER",
    source: str = "IMAGE",
) -> bpy.types.NodeTree:
    """Build (or rebuild) the CVR nodes in the scene's compositor; returns the tree."""
    errors = core_module("errors")
    if mode not in ("ALPHA_OVER", "Z_COMBINE"):
        raise errors.CvrSettingsError(f"mode must be ALPHA_OVER or Z_COMBINE, got {mode!r}")
    if source not in ("IMAGE", "FILE"):
        raise errors.CvrSettingsError(f"source must be IMAGE or FILE, got {source!r}")
    file_image = None
    if source == "FILE":
        path = outputs.frame_path(
            outputs.resolve_path(scene.cvr.output_path, bpy.data.filepath, bpy.app.tempdir or None),
            scene.frame_current,
        )
        file_image = _file_image(path)  # before any change: it may fail
    else:
        _blank_images(scene)
    group_api = uses_node_group(scene)
    tree = compositor_tree(scene)
    remove_own_nodes(tree)
    out = _output_node(tree, group_api)

    rl = _new(tree, "CompositorNodeRLayers", "Render Layers", (0, 300))
    rl.scene = scene
    rl.layer = view_layer.name
    img = _new(tree, "CompositorNodeImage", "Volume Layer", (0, -100))
    img.image = file_image or bpy.data.images[scene_render.IMAGE_NAME]
    colour = img.outputs[0]
    links = tree.links
    if mode == "ALPHA_OVER":
        mix = _new(tree, "CompositorNodeAlphaOver", "Alpha Over", (450, 100))
        links.new(rl.outputs["Image"], _socket(mix.inputs, ("Background",), 1))
        links.new(colour, _socket(mix.inputs, ("Foreground",), 2))
    else:
        view_layer.use_pass_z = True
        mix = _new(tree, "CompositorNodeZcombine", "Z Combine", (450, 100))
        if file_image is not None:
            depth = img.outputs["Depth"]
        else:
            dimg = _new(tree, "CompositorNodeImage", "Volume Depth", (0, -450))
            dimg.image = bpy.data.images[scene_render.DEPTH_IMAGE_NAME]
            depth = dimg.outputs[0]
        links.new(rl.outputs["Image"], mix.inputs[0])
        links.new(rl.outputs["Depth"], mix.inputs[1])
        links.new(colour, mix.inputs[2])
        links.new(depth, mix.inputs[3])
        _set_input(mix, ("Use Alpha",), "use_alpha", True)
        # Z Combine's anti-aliasing blends the two inputs across a depth edge without their
        # alpha; at the rim of the volume layer (alpha 1e-4..1e-2, the layer's depth set,
        # the scene's farther) it drew a dark dotted outline.  The layer is anti-aliased.
        _set_input(mix, ("Anti-Alias",), "use_antialias_z", False)
    target = out.inputs[0]
    for link in list(target.links):
        links.remove(link)
    links.new(mix.outputs[0], target)
    scene.cvr.compositing_mode = mode
    return tree


class CVR_OT_setup_compositing(bpy.types.Operator):
    """Composite the CVR volume layer with the rendered scene (Alpha Over or Z Combine);
    running it again replaces only its own nodes"""

    bl_idname = "cvr.setup_compositing"
    bl_label = "Setup Compositing"
    bl_options = {"REGISTER", "UNDO"}

    mode: EnumProperty(name="Mode", items=COMPOSITING_ITEMS, default="ALPHA_OVER")
    source: EnumProperty(name="Source", items=SOURCE_ITEMS, default="IMAGE")
    render_with_scene: BoolProperty(
        name="Render with Scene",
        description="Turn on Render with Scene for the visible volumes, so that every scene "
        "render (F12, animations) renders the volume layer first",
        default=True,
    )

    def execute(self, context: bpy.types.Context) -> set[str]:
        errors = core_module("errors")
        scene = context.scene
        try:
            build(scene, context.view_layer, self.mode, self.source)
        except (errors.CvrError, OSError) as e:
            self.report({"ERROR"}, f"Cannot set up compositing: {e}")
            return {"CANCELLED"}
        flagged = 0
        if self.render_with_scene:
            for obj in context.view_layer.objects:
                if obj.cvr.is_cvr and obj.visible_get(view_layer=context.view_layer):
                    obj.cvr.render_with_scene = True
                    flagged += 1
            # Every scene render now keeps the layer in step with the volumes it shows.
            scene.cvr.layer_with_scene = True
            # Handlers change data during the render: keep the interface from racing them.
            scene.render.use_lock_interface = True
        what = "Alpha Over" if self.mode == "ALPHA_OVER" else "Z Combine"
        extra = f"; {flagged} volume(s) render with the scene" if flagged else ""
        self.report({"INFO"}, f"CVR layer composited with {what}{extra}")
        return {"FINISHED"}
