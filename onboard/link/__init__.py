"""Inter-agent messages (pure core): the wire format (``messages``) and its AEAD sealing
(``crypto``). The transport that moves them is ``onboard.runtime.radio``.
"""
