# What each benchmark is held to. benchmarks/report.py renders "met" / "not met" beside the
# figures in README.md and docs/results.md against these values, and the scripts read their
# targets from here; a verdict anywhere in the docs refers to a key of this file.

first_command:
  # The README's first command (setup and `transloc3d demo`) in a fresh clone, 2 CPU cores.
  minutes_max: 15

model:
  # TransLoc3D inference at batch 16 on the real submaps, share of the fp32 GEMM peak.
  transloc3d_batch16_pct_of_gemm_peak_min: 35

train:
  # Time outside the network (batch wait, masks, collation, loss) in a batch-32 step.
  outside_network_share_max: 0.10
  # TransLoc3D's batch-32 training step, share of the fp32 GEMM peak.
  transloc3d_batch32_pct_of_gemm_peak_min: 40

retrieval:
  # An approximate index at this many entries against the exact one.
  entries: 1000000
  top1_agreement_min: 0.99
  speedup_vs_exact_min: 20
  build_minutes_max: 10
