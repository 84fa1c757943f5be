CDF this is not a NetCDF file
