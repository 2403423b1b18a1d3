"""The fleet orchestrator side: simulated door world, TaskNet and R2SNet training pipelines,
onboarding, adaptation workers, the simulated multi-robot fleet and the `fleet` CLI."""
