"""Pictures of flows: projected tracks on images, 3D plots."""
