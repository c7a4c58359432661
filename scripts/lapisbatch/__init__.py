"""The batch tool behind ``scripts/lapis_batch.py``, one module per concern (each imports only
those above it):

common          exit codes, file formats, value attribute names, BatchError; temporary file names
steps           the --step syntax, checked against the operators' RNA once Blender is loaded
inputs          files, folders and globs -> Input; file checks; NaN and infinity scans
cli             the argument parser and its --help text; parse_args -> Plan
signals         SIGTERM and SIGINT: stopping a run, and holding them off where a stop does harm
report          progress, warning and error lines; the --report JSON; the summary table
blender_output  Blender's own output around each call, sorted into warnings and progress
outputs         staging, claiming and committing output files; writers; completeness checks
session         the Blender session (read, run steps, write meshes); one input through it
jobs            --jobs worker processes: the parent's pool and the worker's loop
runs            all inputs or nothing, or each input on its own
main            main(): command line to exit code; the stdout relay of the script

What a run changes in a module's globals (``report._report``, ``signals._signalled``,
``outputs._IN_WORKER``, ...) is read as an attribute of that module, never imported by name: an
imported name keeps the value it had at import, and a test that patches the module would not
reach it.
"""
