"""Parsing the files an agent is configured by: scenarios (``scenarios``), the agent config
(``agent``), channel (``channels``), vehicle (``vehicles``) and key (``keys``) files, and the
autopilot link URLs (``urls``).

The edge between files and the core: it reads the files it is given and returns frozen dataclasses
of the core; it opens no socket, reads no clock and speaks no MAVLink.
"""
