"""Reliability drills against a real `corsair serve` on loopback (`corsair drill`, run.py): the
server and the index it serves (server.py), the requests and their figures (traffic.py), the
load and soak drills (load.py), the reload, SIGKILL and SIGTERM drills (faults.py) and their
table in docs/reliability.md (report.py). tests/reliability runs the same drills, smaller."""
