"""The course's instructor and TA tool: build, check and grade the labs on nbgrader."""
