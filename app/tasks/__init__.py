"""The job kinds: thin adapters from a job's parameters to one library function each."""
