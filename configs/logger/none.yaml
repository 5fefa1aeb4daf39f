# No loggers (e.g. for benchmarks of training speed).
{}
