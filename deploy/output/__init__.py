"""What a run leaves behind for people: the Rerun recording and rendered pictures."""
