"""The onboard companion: types, frame sources, detector, localizer, tracker, MAVLink link,
threads, flight log and CLI."""
