"""Log sources: read a recording and yield SensorFrames in time order."""
