"""Flight logs (shell): the MCAP writer and reader (``mcap_io``) and the run folder's flight log
(``flightlog``).
"""
