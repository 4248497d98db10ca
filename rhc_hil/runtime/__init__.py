"""What every process of the rig uses alike, below the law and the processes: the period
arithmetic of a fixed-rate loop and the start-up heap's freezing. It imports nothing of ours,
so the drive and the controller share it without depending on each other."""
