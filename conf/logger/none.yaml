# No logger (debug and tests).
