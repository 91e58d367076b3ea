add_library(metaadapt_testing INTERFACE)
add_library(metaadapt::testing ALIAS metaadapt_testing)
target_include_directories(metaadapt_testing INTERFACE ${PROJECT_SOURCE_DIR})
