-- The DEM backend a job asks for (its scenario's dem.backend: 'cpu' or 'gpu'); NULL when it
-- asks for none, and then any worker may claim it. A worker claims only the jobs that ask for
-- its own backend or for none.
ALTER TABLE jobs ADD COLUMN backend TEXT;
