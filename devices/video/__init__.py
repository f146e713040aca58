"""Video for xrtk: sources (cameras, renders), the XRoboToolkit headset sink, a browser sink.

Modules: :mod:`.protocol` (the TCP 13579 control channel and the 12345 video framing, byte by
byte), :mod:`.codec` (H.264 encoder/decoder wrappers around PyAV), :mod:`.pattern` (the synthetic
test pattern with frame number and capture time in the pixels), :mod:`.sources`, :mod:`.headset`,
:mod:`.browser`, :mod:`.loopback` (a receiver that plays the headset) and :mod:`.commands`
(``xrtk video test`` and ``xrtk bench video``).
"""
