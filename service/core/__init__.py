"""The guidance maths: vessel model, observer, backstepping law, reference, sampled-loop analysis.

No files, sockets, clocks or globals: every function is of its arguments alone, so one
implementation serves the in-process simulator, the batch study, the SITL and the service.
"""
