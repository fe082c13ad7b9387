"""facereg: raw textured 3D face scans to animated faces.

Implements Mattos, Mena-Chalco & Cesar, "3D facial animation based on structural registration":
structural landmarking, dense registration by subdivision, animation by interpolation, expression
transfer, caricature and MPEG-4 parametric animation. All coordinates inside are millimetres.
"""

__version__ = "0.1.0"
