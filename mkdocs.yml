# The documentation site: `pip install -e ".[docs]" && mkdocs build --strict` (CI runs it).
site_name: cbf_marl
site_description: Safe multi-agent navigation with control barrier functions (PettingZoo env, the paper's CBF policies, Monte Carlo, safe RL)
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
markdown_extensions:
  - tables
  - toc:
      permalink: true
      # GitHub's anchors, so that a link works on GitHub and on the site alike
      slugify: !!python/object/apply:pymdownx.slugs.slugify {kwds: {case: lower}}
  - admonition
  - pymdownx.highlight
  - pymdownx.superfences
# strict: every broken link or anchor fails the build
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Guides:
      - Install, tests and CI: install.md
      - The environment: env.md
      - The policies: policies.md
      - Monte Carlo (Tables I and II): montecarlo.md
      - Deviations from the paper: deviations.md
      - Learned nominal (RL): rl.md
      - Nominal controllers (two-weight LQR, ORCA): nominals.md
      - Scenes and deadlock resolution: scenes.md
      - Beyond the paper: beyond.md
      - Scale and speed: scale.md
      - Architecture: architecture.md
      - Errors, interrupts and limits: robustness.md
  - Results:
      - results/index.md
      - Deviations, one run each: results/deviations.md
      - RL vs LQR: results/rl_vs_lqr.md
      - The LQR gain front: results/rl_front.md
      - Gated front, per seed:
          - Seed 1: results/rl_front_gated_seed1.md
          - Seed 3: results/rl_front_gated_seed3.md
          - Seed 4: results/rl_front_gated_seed4.md
          - Seed 5: results/rl_front_gated_seed5.md
          - Seed 6: results/rl_front_gated_seed6.md
          - Seed 7: results/rl_front_gated_seed7.md
          - Seed 8: results/rl_front_gated_seed8.md
          - Seed 9: results/rl_front_gated_seed9.md
          - Seed 10: results/rl_front_gated_seed10.md
          - Seed 11: results/rl_front_gated_seed11.md
      - The two-weight LQR front: results/rl_front_2w.md
      - Two-weight front, per seed:
          - Seed 8: results/rl_front_2w_seed8.md
          - Seed 9: results/rl_front_2w_seed9.md
          - Seed 10: results/rl_front_2w_seed10.md
          - Seed 11: results/rl_front_2w_seed11.md
          - Seed 12 (tuning): results/rl_front_2w_seed12.md
      - Gated two-weight front, per seed:
          - Seed 8: results/rl_front_2w_gated_seed8.md
          - Seed 9: results/rl_front_2w_gated_seed9.md
          - Seed 10: results/rl_front_2w_gated_seed10.md
          - Seed 11: results/rl_front_2w_gated_seed11.md
          - Seed 12 (tuning): results/rl_front_2w_gated_seed12.md
      - Safe-RL comparison: results/safe_rl.md
      - Safe RL on the hard scenes: results/safe_rl_scenes.md
      - Safe RL on the hard scenes, 5M agent-steps: results/safe_rl_scenes_5m.md
      - Scene tables: results/scenes.md
      - Scene tables per nominal (N = 8): results/scene_tables_n8.md
      - Scene tables, ORCA (N = 8): results/scene_tables_n8_orca.md
      - Scene tables per nominal (N = 16): results/scene_tables_n16.md
      - Liveness targets:
          - N = 8: results/scene_targets_n8.md
          - N = 16: results/scene_targets_n16.md
          - N = 24: results/scene_targets_n24.md
      - MARL baselines (TorchRL, BenchMARL): results/baselines.md
      - SB3 PPO defaults on arena_rl_v0: results/sb3_default_ppo.md
