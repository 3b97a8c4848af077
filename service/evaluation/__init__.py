"""``stillpoint evaluate``: Stillpoint's settings against peer stabilizers on the same clips.

Modules: ``clips`` (inputs: synthetic clips of ``service.sim`` and real clips), ``peers``
(FFmpeg vid.stab / deshake, the vidstab package; ``vidstab_runner`` runs the latter in a
child process), ``ecc`` (image-based residual), ``geometry`` (grid distances, warp
decomposition, motion fits), ``liu`` / ``itf`` (measures beside ``service.quality``'s),
``meter`` (every measure of one method on one clip), ``runner`` (one clip, every method;
the ``lockstep`` loop the engine benchmark shares), ``report`` / ``plots`` (outputs),
``cli`` (the subcommand). Definitions of every measure: ``METRICS.md`` beside this file.
"""
