"""Speed, memory and quality benchmarks. Each prints its figures and a ratio against an anchor measured in the
same run, because absolute times drift on a shared machine. Run with ``python -m benchmarks [--quick] [NAME...]``."""
