"""Remote pipelines over Zenoh: a robot served by one process (``xrtk serve``) and driven by another.

Modules: ``session`` (the pipeline's ``zenoh:`` section, opening a session), ``schema`` (the versioned
messages), ``serve`` (``xrtk serve``: the robot side), ``robot`` (robot backend ``remote``: the operator
side). See docs/remote.md.
"""
