"""How a run is executed, not what it computes: the submap scheduler, the bundle
adjustment jobs and the executors that run them (in process, local worker processes, Ray),
the out-of-memory retry, and the run's timers, progress bars and GPU warm-up.

=================  ==============================================================
module             holds
=================  ==============================================================
:mod:`.scheduler`  :class:`SubmapScheduler`: priors on the driver, BA through an executor
:mod:`.jobs`       :class:`BAJob`, :class:`BAOutcome`, :func:`run_ba_job` (one submap's BA)
:mod:`.executors`  the :class:`Executor` protocol and its three implementations
:mod:`.oom`        :func:`retry_on_oom`, :func:`shrink_ba`
:mod:`.progress`   :class:`Timer`, :class:`Progress`, :class:`WarmUp`, :func:`run_log`
=================  ==============================================================
"""
