# The documentation site: `make docs` (mkdocs build --strict) writes it into build/site/.
site_name: projkin
site_description: Visual servoing of robot arms with projective kinematics and two uncalibrated cameras
docs_dir: docs
site_dir: build/site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - content.code.copy
    - search.highlight

# docs/hooks/ holds the build's hooks, not pages.
exclude_docs: |
  hooks/

hooks:
  - docs/hooks/projkin_docs.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              # "a, b: ..." documents two parameters at once in this code's docstrings.
              warn_unknown_params: false
              warn_missing_types: false
            show_source: false
            members_order: source
            show_root_heading: true
            show_root_full_path: true
            show_submodules: false
            heading_level: 2
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: false
            filters: ["!^_"]

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      # --8<-- "benchmarks/results/x.md" includes a results file as it is.
      base_path: !relative $config_dir
      check_paths: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The lab:
      - The lab: lab.md
      - Lessons: lessons.md
  - CLI and file formats:
      - Formats and commands: interface.md
      - Command reference: cli.md
      - The servo protocol: servo.md
      - Safety and limits: safety.md
  - A real rig: real-rig.md
  - The method:
      - The maths: method.md
      - Joints, lenses and robots: joints-lenses.md
      - Uncertainty and trial design: uncertainty.md
  - Benchmarks:
      - benchmarks/index.md
      - Comparison with calibrated methods:
          - benchmarks/compare/index.md
          - The comparison: benchmarks/compare/compare.md
          - Cross-check against Corke's toolbox: benchmarks/compare/corke-crosscheck.md
      - Robustness: benchmarks/robustness.md
      - Fit reliability:
          - benchmarks/fit-reliability/index.md
          - σ = 0.5 px, pinhole: benchmarks/fit-reliability/fit-reliability.md
          - σ = 1 px, pinhole: benchmarks/fit-reliability/fit-reliability-sigma1.md
          - σ = 0.5 px, lens test: benchmarks/fit-reliability/fit-reliability-auto.md
          - σ = 1 px, lens test: benchmarks/fit-reliability/fit-reliability-auto-sigma1.md
          - σ = 0.5 px, before: benchmarks/fit-reliability/fit-reliability-before.md
          - σ = 1 px, before: benchmarks/fit-reliability/fit-reliability-sigma1-before.md
      - Generality across arms:
          - benchmarks/generality/index.md
          - Full run: benchmarks/generality/generality.md
          - Quick run: benchmarks/generality/generality-quick.md
      - The lens decision:
          - benchmarks/lens-decision/index.md
          - Centred lenses: benchmarks/lens-decision/lens-decision.md
          - Centres 80 px off: benchmarks/lens-decision/lens-decision-offset80.md
          - Centres 80 px off, held fixed: benchmarks/lens-decision/lens-decision-offset80-fixed-centre.md
          - Shrinkage lens (a record): benchmarks/lens-decision/lens-decision-shrink.md
      - Planned trials and the lens:
          - benchmarks/lens-plan/index.md
          - Three draws: benchmarks/lens-plan/lens-plan-draws3.md
          - One draw: benchmarks/lens-plan/lens-plan.md
          - Quick run: benchmarks/lens-plan/lens-plan-quick.md
          - Quick run, ten draws: benchmarks/lens-plan/lens-plan-quick-draws10.md
      - Planned vs uniform trials:
          - benchmarks/trial-design/index.md
          - Full run: benchmarks/trial-design/full-run.md
          - σ = 0.1 px, one draw: benchmarks/trial-design/design-sigma0.1-draws1.md
          - σ = 0.1 px, one draw, region ± 0.5: benchmarks/trial-design/design-sigma0.1-draws1-region0.5.md
      - Servo at the speed limit: benchmarks/speed-limit.md
      - Servo step time: benchmarks/step-time.md
      - The settle:
          - benchmarks/settle/index.md
          - Full run: benchmarks/settle/settle.md
          - Quick run: benchmarks/settle/settle-quick.md
      - Hand-set targets:
          - benchmarks/hand-targets/index.md
          - The lab's settle: benchmarks/hand-targets/hand-targets.md
          - No settle: benchmarks/hand-targets/hand-targets-settle0.md
          - Quick run: benchmarks/hand-targets/hand-targets-quick.md
      - Redundant arms: benchmarks/redundant-motion.md
      - More cameras, cameras that move:
          - benchmarks/cameras/index.md
          - Full run: benchmarks/cameras/cameras.md
          - Quick run: benchmarks/cameras/cameras-quick.md
      - Through a real camera:
          - benchmarks/real-camera/index.md
          - Full run: benchmarks/real-camera/real-camera.md
          - Quick run: benchmarks/real-camera/real-camera-quick.md
      - Self-calibration: benchmarks/metric.md
      - Cameras in the robot frame: benchmarks/hand-eye.md
      - Real images:
          - benchmarks/render/index.md
          - Full run: benchmarks/render/render.md
          - Render timing on OSMesa: benchmarks/render/render-timing-osmesa.md
      - Calibration time and memory:
          - benchmarks/calibration-cost/index.md
          - Extra samples: benchmarks/calibration-cost/scaling.md
          - Long trial motions: benchmarks/calibration-cost/scale.md
          - Long trial motions, a lens: benchmarks/calibration-cost/scale-k1.md
          - IK and metric at 8–32 joints: benchmarks/calibration-cost/scale-joints.md
          - CPU over problem size: benchmarks/calibration-cost/calibration-cpu.md
          - Before and after, lens test: benchmarks/calibration-cost/calibration-cpu-pair.md
          - Before and after, pinhole: benchmarks/calibration-cost/calibration-cpu-pair-none.md
          - The lens test's cost: benchmarks/calibration-cost/lens-cpu.md
      - The lab under load: benchmarks/lab-load.md
      - Core timings: benchmarks/core.md
      - Fault campaign: benchmarks/faults.md
  - API reference:
      - api/index.md
      - projkin.geometry: api/geometry.md
      - projkin.estimation: api/estimation.md
      - projkin.control: api/control.md
      - projkin.metric: api/metric.md
      - projkin.vision: api/vision.md
      - projkin.io: api/io.md
      - projkin.cli: api/cli.md
      - projkin.sim: api/sim.md
      - projkin.baselines: api/baselines.md
      - app (the lab): api/app.md
