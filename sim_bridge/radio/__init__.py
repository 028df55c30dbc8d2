"""The radio between agents on the bench and in the lockstep: the channel simulation
(``channel_sim``) and the UDP radio emulator (``emulator``).
"""
