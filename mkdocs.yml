site_name: spacecl
site_description: Post-capture identification and reactionless control of space manipulators, generated C and a Python runtime
docs_dir: docs
site_dir: site
strict: true
validation:            # under strict every one of these is an error
  omitted_files: warn
  not_found: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
theme:
  name: readthedocs
  highlightjs: true
  navigation_depth: 3
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
exclude_docs: |
  */series/
  */series.*
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Model files and URDF arms: models.md
  - Scenario keys: inputs.md
  - The closed loop: closed-loop.md
  - Identification under noise: identification.md
  - Pseudoinverse against the QP: prioritization.md
  - Campaigns: campaigns.md
  - Generated C and embedded targets: generated-c.md
  - Performance: performance.md
  - Architecture: architecture.md
  - The paper:
      - The paper reproduced: paper.md
      - Paper map: paper-map.md
      - Conventions: conventions.md
  - Results:
      - Real arms: arms.md
      - Excitation design: excitation.md
      - Cortex-M measurements: embedded.md
      - Section 5 reproduced: reproduce/report.md
      - Noise study: noise/report.md
      - Errors-in-variables compensation: noise/bias_compensation/report.md
      - NEES, nominal sensors: nees/report.md
      - NEES, low sensors: nees_low/report.md
      - NEES, high sensors: nees_high/report.md
      - Campaign, pinv against QP: campaign/report.md
      - Comparison, paper run: compare/comparison.md
      - Comparison, tumbling capture: capture/comparison.md
      - Comparison, Kinova Jaco2: arms/kinova_jaco2/comparison.md
      - Comparison, Panda: arms/panda/comparison.md
      - Comparison, Panda excited: arms/panda_excited/comparison.md
      - Comparison, UR5: arms/ur5/comparison.md
      - Comparison, UR5 excited: arms/ur5_excited/comparison.md
