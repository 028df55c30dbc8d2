"""Parsing the files an agent is configured by: scenarios, the agent config, channel, vehicle and
key
files.

The edge between files and the core: it reads the files it is given and returns frozen dataclasses
of the core; it opens no socket, reads no clock and speaks no MAVLink.
"""
