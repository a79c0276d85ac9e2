"""``python -m bench_sim ...`` is ``hil bench ...``."""
from hil.commands.bench import command

command(prog_name="python -m bench_sim")
