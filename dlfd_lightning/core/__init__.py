"""The core: constants, errors, atomic files, the data spec, what a process may do alone; it imports nothing of ours."""
