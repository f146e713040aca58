"""Drop-in replacements of other stacks' Python modules, backed by xrtk.

:mod:`.xrobotoolkit_sdk` is the official XRoboToolkit ``xrobotoolkit_sdk`` module's API on xrtk's
own headset server (no PC service, no compiled wheel); :mod:`.commands` adds ``xrtk sdk-run``,
which runs an unchanged script that imports ``xrobotoolkit_sdk`` with that module in its place.
"""
