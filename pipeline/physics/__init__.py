"""Physics: pure functions on arrays, no I/O (joint laws, structure, statics,
cutting, lobes, SLOP synthesis, time-domain simulation)."""
