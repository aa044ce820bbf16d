"""Imported once by a local worker pool's fork server (:func:`orchardmap.parallel.
start_pool`) before it forks the workers: one thread per numeric library, then what building
a chunk imports and the ray walk's compiled kernel (:func:`orchardmap.chunks.warm_up`), so
that every worker forked from the server starts with them instead of spending its first
seconds importing and loading kernels."""

from orchardmap.threads import limit_process

limit_process(1)

from orchardmap.chunks import warm_up  # noqa: E402 - after the thread limits

warm_up()
