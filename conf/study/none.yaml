# No study (the default): every other run is unaffected. Run one with `python -m pipeline stage=study study=NAME`
# (NAME: a file of this folder); what a study is and this format: docs/studies.md.
name: none          # the study's dataset name (none: no study)
kind: none          # none | grid (a design study) | montecarlo (an uncertainty study)
parameters: {}      # the varied configuration keys: none
