"""Landmarks in the browser: semi-automatic correction (paper section III.A.3) and marking from scratch.

``facereg correct`` serves a local page (127.0.0.1 only, a secret token in the printed URL) that
shows a scan with its matched landmarks in 3D, coloured by the matcher's confidence. Select a
landmark, click where it should be on the surface (or drag it): it moves there and is pinned;
accept, undo / redo, "Re-run matching" around the pinned ones (moving a landmark only where the
matcher's cost is lower), "Save" (atomically, to the one path given at start). ``--batch DIR``
steps through a folder of scans, worst first. With the model, it is shown beside the scan (fitted
onto it by the shared landmark names, cameras linked, the selected landmark's model point ringed);
``--preview REG.glb`` adds a registered mesh's morph targets with a weight slider. ``facereg mark``
serves the same page to place a template's points on a mesh from scratch.
:mod:`facereg.viewer.demo_scene` makes procedural faces to show all this without scan data.
"""
