"""The onboard process (shell): its loop body (``loop``), the guidance adapters and thread
(``guidance``), the UDP radio (``radio``) and the process with its CLI (``process``).
"""
