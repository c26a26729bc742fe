"""The plan document (atugv.plan/1): its typed reader, writer, id, and the result of a planning call."""
