"""Tools beside the trainer, each a ``python -m brax_safe.tools.<name>`` command: the jobs
runner (GPU and CPU batches), and what makes the results pages."""
