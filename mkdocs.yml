site_name: rehab-hil
site_description: A hardware-in-the-loop CAN motor-controller service for an elbow rehabilitation exoskeleton
repo_url: https://github.com/rehab-hil/rehab-hil
edit_uri: edit/main/docs/
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - pymdownx.superfences
  - toc:
      permalink: true

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

not_in_nav: |
  /dashboard-*.txt

nav:
  - Home: index.md
  - Research engineer:
      - Simulator: research/simulator.md
      - Paper reproduction: research/paper.md
      - Estimation on real sensors: research/estimation.md
      - Session data: research/data.md
      - The simulated patient: sim-patient.md
      - The patient in the loop: interaction.md
  - Lab engineer:
      - Commissioning checklist: lab/commissioning.md
      - Homing, drive limits and the e-stop: commissioning-homing.md
      - Running the service: lab/service.md
      - CAN, drives and the bus budget: lab/can.md
      - Safety: lab/safety.md
      - The dashboard: lab/dashboard.md
  - Clinician:
      - Guide: clinician.md
      - One-page card: clinician-card.md
  - Reference:
      - CLI: reference/cli.md
      - Control protocol: reference/protocol.md
      - Configuration: config-reference.md
  - Developer:
      - Architecture: architecture.md
      - Development: development.md
      - Design: design.md
      - Hazard analysis: hazards.md
      - Safety evidence: safety-evidence.md
      - Safety report (example): safety-report-example.md
