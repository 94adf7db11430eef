"""Run bookkeeping: which folders are ours and who writes them now (markers, locks), the output guard, the
run records, and the fingerprints that tell a resumed run what changed."""
