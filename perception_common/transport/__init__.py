"""Everything that crosses Zenoh: configurations that obey the loopback rule (``zenoh_config``),
the key space (``keys``), the versioned wire format (``wire``), the upload bundle protocol
(``bundle``) and the plain-Python Zenoh router (``router``)."""
