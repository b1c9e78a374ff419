"""The performance tooling: the lecture's workloads timed against OpenGL on Mesa's llvmpipe.

workloads defines the scenes and times them (`raster bench`); llvmpipe is the peer at its honest
best (a GL program generated per scene); limits measures this machine's peak FLOP/s and bandwidth
(the roofline the bench reports against); experiments reruns the one-off measurements behind
docs/performance.md. None of it uses Mitsuba; bench imports raster, never the other way round.
"""
