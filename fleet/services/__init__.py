"""The fleet's long-running services and the launcher that starts them: the orchestrator
(``orchestrator`` with its upload handling in ``uploads``), adaptation workers (``worker``) and the
process supervisor used by the demo, the tests and the benchmarks (``supervisor``)."""
