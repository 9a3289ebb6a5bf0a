"""A Zenoh router in a Python process (``arl run`` starts one on loopback)."""
