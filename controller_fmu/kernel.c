/* coopcl controller kernel: the per-step arithmetic of controller_fmu/core.py in C.
 *
 * Placeholder (work in progress): the module only announces its ABI.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#ifndef COOPCL_KERNEL_NAME
#define COOPCL_KERNEL_NAME _kernel
#endif
#define STR_(x) #x
#define STR(x) STR_(x)
#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)

#define KERNEL_ABI 1

static PyMethodDef methods[] = {
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, STR(COOPCL_KERNEL_NAME), "coopcl controller kernel", -1, methods,
};

PyMODINIT_FUNC CAT(PyInit_, COOPCL_KERNEL_NAME)(void) {
    PyObject* m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    if (PyModule_AddIntConstant(m, "ABI", KERNEL_ABI) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
