"""Semi-automatic landmark correction in the browser (paper section III.A.3).

``facereg correct`` serves a local page (127.0.0.1 only) that shows a scan with its matched
landmarks in 3D, coloured by the matcher's confidence. Select a landmark, click where it should be
on the surface: it moves there and is pinned. "Re-run matching" matches the unpinned landmarks
again around the pinned ones; "Save" writes the landmark file (atomically).
"""
