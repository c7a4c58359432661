"""pytest plugin: end the test process without Blender 4.2's crash at exit.

The bpy 4.2 module segfaults in its C++ exit handlers after an undo step
(``SpaceType`` destructors free Python classes after the interpreter is
gone: ``bpy_class_free`` → ``PyGILState_Ensure`` with no interpreter). The
tests have all run and been reported by then, so the process leaves with
pytest's own exit status, skipping those handlers. Blender 5.3 is not
affected and exits normally.
"""

import os
import sys

_status = {}


def pytest_sessionfinish(session, exitstatus):
    _status["code"] = int(exitstatus)


def pytest_unconfigure(config):
    bpy = sys.modules.get("bpy")
    if bpy is not None and tuple(bpy.app.version) < (5, 0, 0) and "code" in _status:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_status["code"])
