"""TagNav link: everything that touches the outside (MAVLink, video, Zenoh, fake vehicle)."""
