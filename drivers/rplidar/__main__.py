"""``python -m drivers.rplidar --link fake-rplidar``: run a fake RPLIDAR S2 on a pty (see ``fake.main``)."""

from .fake import main

raise SystemExit(main())
