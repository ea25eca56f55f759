"""The core: constants, errors, atomic files, the data spec and what a process may do alone; imports nothing of the package."""
