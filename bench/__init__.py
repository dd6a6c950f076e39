"""Everything that measures corsair: the paper's tables (`corsair eval`), the service's
benchmark (`corsair bench`), two revisions side by side (`python -m bench.ab`), the memory and
index-scale studies, the encoder's stage times, the Open3D baseline and the reliability drills.

Depends on the service (and on model/ for the generated shapes); nothing in service/ imports it,
and neither the wheel nor the image carries it.
"""
