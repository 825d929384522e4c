"""The benchmark side: scenarios (simulator, real data), runs, the paper's tables and figures, the
multi-world study, the command line. Nothing happens at import: a program's set-up (single-threaded
BLAS, signal handlers) is ``program.start()``, called by each entry point."""
