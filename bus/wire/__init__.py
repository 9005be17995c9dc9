"""What is on the wire: the header and every message's codec, the key table (messages), the
control plane's typed bodies (control_plane), and who may publish each key (security)."""
