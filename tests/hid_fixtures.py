"""In-memory HID transport for a 3Dconnexion space mouse: re-exported from ``athena_hil.sim.hid``.

The one stand-in (a real USB space mouse cannot exist on the CI machine);
it moved into the package so that ``athena-hil run --sim --input sim-spacemouse``
and the fault matrix can use it too.  See ``athena_hil/sim/hid.py``.
"""

from athena_hil.sim.hid import (  # noqa: F401  (re-exports for the tests)
    COMBINED_LAYOUT_DEVICES,
    REPORT_BUTTONS,
    REPORT_ROTATION,
    REPORT_TRANSLATION,
    FakeHIDDevice,
    buttons_report,
    combined_report,
    open_fake_spacemouse,
    rotation_report,
    translation_report,
)
