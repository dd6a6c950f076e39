"""Browser tests of the web viewer (viewer/), served by a real `corsair serve`."""
