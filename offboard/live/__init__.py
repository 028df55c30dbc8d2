"""The bench's live view: its progress line and Foxglove stream, fed by the onboard
processes' live datagrams (:mod:`onboard.runtime.live`)."""
