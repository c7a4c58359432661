"""Live enhancement: cache the smoothed mesh once, then every α is one blend and one write.

``x* = x_out + α (x_in − x_out)`` with ``x_in`` and ``x_out`` fixed for the
session, so dragging α costs O(n) numpy work and one write per update (a ``foreach_set`` in
Object Mode; in Edit Mode the moved BMesh vertices one by one, BMesh having no bulk write)
instead of a new smoothing run.
"""

import bmesh
import numpy as np

from ..core.enhancement import blend
from .mesh_io import mirrored, write_positions, x_mirror_pairs

__all__ = ["LiveEnhancement", "MeshChanged"]


class MeshChanged(Exception):
    """A mesh of the session was edited by a Blender tool while the session ran (elements added
    or removed, vertices moved or reordered): its cached positions no longer belong to its vertices."""


#: Vertices whose positions each update checks are still what the session last wrote: a tool
#: that moved or reordered vertices meanwhile is caught before its work is written over.
CHECKED_VERTICES = 256


def _element_counts(data):
    """(vertices, edges, faces) of the mesh as Blender shows it now (its edit mesh in Edit Mode)."""
    if data.object.mode == "EDIT":
        bm = bmesh.from_edit_mesh(data.mesh)
        return len(bm.verts), len(bm.edges), len(bm.faces)
    mesh = data.mesh
    return len(mesh.vertices), len(mesh.edges), len(mesh.polygons)


def _positions_of(data, index):
    """(k,3) float32 positions of vertices ``index`` as Blender shows them now (same counts assumed)."""
    if data.object.mode == "EDIT":
        verts = bmesh.from_edit_mesh(data.mesh).verts
        verts.ensure_lookup_table()
    else:  # (the shape key the session works on, if Edit Mode showed one)
        verts = data.mesh.vertices if data.shape_key is None else data.shape_key.data
    return np.array([verts[i].co[:] for i in index.tolist()], dtype=np.float32).reshape(-1, 3)


class LiveEnhancement:
    """Smoothed positions of some meshes, ready to be blended with any α.

    ``targets``: list of :class:`~.mesh_io.MeshData`; ``smoothed``: their
    smoothed positions ``(n,3) float64``, in the same order.
    """

    def __init__(self, targets, smoothed):
        self.targets = list(targets)
        self.smoothed = list(smoothed)
        # Only vertices that smoothing moved can change (and their X Mirror partners): Edit-Mode
        # writes touch just those.
        self.moved = [(s != d.positions).any(axis=1) for d, s in zip(self.targets, self.smoothed)]
        for data, moved in zip(self.targets, self.moved):
            pairs = x_mirror_pairs(data)
            if pairs is not None:
                moved[pairs[1]] = True
        self.counts = [_element_counts(d) for d in self.targets]
        rng = np.random.default_rng(0)
        self.checked = [np.sort(rng.choice(d.n_vertices, min(d.n_vertices, CHECKED_VERTICES), replace=False))
                        for d in self.targets]
        self._written([d.positions for d in self.targets])
        self.alpha = None

    def _written(self, positions):
        """Remember the checked vertices' positions as written (float32, as Blender stores them)."""
        self.expected = [np.asarray(P[i], dtype=np.float32) for P, i in zip(positions, self.checked)]

    def positions(self, alpha):
        """Blended positions per target for ``alpha`` (ValueError if they would overflow), the
        X Mirror partners of the selected vertices following them (Edit Mode)."""
        return [mirrored(d, blend(d.positions, s, alpha)) for d, s in zip(self.targets, self.smoothed)]

    def follow_modes(self):
        """Write where each mesh is now: Tab during the session moves it between its edit mesh and
        its own arrays (ReferenceError if the object is gone; :class:`MeshChanged` if a Blender
        tool added or removed elements meanwhile, when writing would scramble the mesh)."""
        for data, counts, index, expected in zip(self.targets, self.counts, self.checked, self.expected):
            data.edit_mode = data.object.mode == "EDIT"
            if _element_counts(data) != counts:
                raise MeshChanged(f"'{data.object.name}' gained or lost vertices, edges or faces")
            if not np.array_equal(_positions_of(data, index), expected):
                raise MeshChanged(f"'{data.object.name}' had vertices moved or reordered")

    def apply(self, alpha):
        """Write the meshes for ``alpha``; returns the blended positions."""
        self.follow_modes()
        blended = self.positions(float(alpha))
        for data, X, moved in zip(self.targets, blended, self.moved):
            write_positions(data, X, changed=moved)
        self._written(blended)
        self.alpha = float(alpha)
        return blended

    def restore(self):
        """Put the original positions back (bit-exact: they are the float32 values read)."""
        self.follow_modes()
        for data, moved in zip(self.targets, self.moved):
            write_positions(data, data.positions, changed=moved)
        self._written([d.positions for d in self.targets])
        self.alpha = None
