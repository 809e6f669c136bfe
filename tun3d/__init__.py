"""TUN3D: joint 3D object detection and room layout estimation."""
